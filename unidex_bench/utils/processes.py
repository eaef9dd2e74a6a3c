"""Worker processes that start in milliseconds: a fork server that has imported the simulation and policy
stack once (torch, ManiSkill, SAPIEN, TorchRL: about 4-5 s per process when each worker spawns a fresh
interpreter) and forks every later worker from that state. The evaluator's pools and the PPO rollout
workers start theirs this way.

The standard library does the forking (``multiprocessing``'s "forkserver" start method); this module only
keeps one list of modules to preload for the whole process, since the fork server is one per process and
reads its preload list once, when it starts: a caller that comes after the server is running gets workers
that import what the server lacks themselves (slower, the same behaviour)."""

from __future__ import annotations

import multiprocessing as mp
import os

_PRELOAD: list[str] = []


def preloaded_context(modules: list[str]):
    """A multiprocessing context whose workers fork from a server that imported ``modules`` (and those
    every earlier caller in this process named, if the server has not started yet); "spawn" where the
    platform has no fork server. A forked worker inherits the server's environment variables, not this
    process's: pass ``dict(os.environ)`` to the worker and call ``take_environment`` there first."""
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    for name in modules:
        if name not in _PRELOAD:
            _PRELOAD.append(name)
    context = mp.get_context("forkserver")
    context.set_forkserver_preload(list(_PRELOAD))  # no effect once the server runs
    return context


def take_environment(environ: dict) -> None:
    """Make ``environ`` (the starting process's variables) this worker's: one forked from the fork server
    inherits the server's instead (see ``preloaded_context``)."""
    os.environ.clear()
    os.environ.update(environ)
