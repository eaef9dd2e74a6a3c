"""unidex-bench: ManiSkill3 visuo-tactile dexterous grasp-and-lift benchmark (UniDex-ViTac).

``import unidex_bench`` registers the tasks with gymnasium lazily (see ``registration``): the first
``gym.make("UniDexGraspLift-...")`` imports ManiSkill and registers the ``panda_allegro`` agent and the
tasks with it. ``unidex_bench.registration.load()`` does so at once.
"""

from unidex_bench.registration import register_lazily

__version__ = "0.1.0"

register_lazily()


def __getattr__(name: str):
    # `unidex_bench.agents` / `unidex_bench.tasks` without importing them first, as before registration was lazy
    if name in ("agents", "tasks"):
        import importlib

        from unidex_bench.registration import load

        load()
        return importlib.import_module(f"unidex_bench.{name}")
    raise AttributeError(f"module 'unidex_bench' has no attribute {name!r}")
