"""Remote policies over a websocket with msgpack-encoded arrays (the openpi pattern, no pickle).

Protocol: on connect the server sends its metadata (name, obs_mode, control_mode, action_dim). The
client then sends {"id", "cmd": "reset", "num_envs", "keys"} or {"id", "cmd": "act", "obs"} and gets back
{"id", "ok": true} / {"id", "action": array} or {"id", "error": text}. Arrays travel as
{"__ndarray__", dtype, shape}. ``keys`` are the episodes' random keys (``Policy.reset``), never the trial
seeds; a server that still reads "seeds" gets None and draws as for keys 0 .. n-1.

Robustness (a late, lost or malformed reply must never become the answer to another request):
- every request carries a fresh id and the server echoes it; replies with another id (a late answer to
  a request that already timed out) are discarded;
- every call has a deadline; a reply that is not msgpack, or not a mapping, is a protocol error;
- frames are bounded (``max_message_bytes``) both ways; an oversized frame closes the connection;
- a dropped connection is reopened with exponential backoff on the next call. A ``reset`` is then
  retried (it starts from nothing); an ``act`` fails (the server may have lost its episode state), so
  the evaluator records that trial as failed by error.
"""

from __future__ import annotations

import itertools
import time

import msgpack
import numpy as np

from unidex_bench.evaluation.policy import Policy

MAX_MESSAGE_BYTES = 2**26  # 64 MiB: a batch of 256 visuo-tactile observations is ~3 MiB


class ProtocolError(RuntimeError):
    """The server sent something that is not a reply of this protocol."""


def _default(obj):
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": obj.tobytes(), "dtype": obj.dtype.str, "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _hook(obj):
    if "__ndarray__" in obj:
        return np.frombuffer(obj["__ndarray__"], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"])
    return obj


def pack(obj) -> bytes:
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(data: bytes):
    return msgpack.unpackb(data, object_hook=_hook, raw=False)


def serve(policy: Policy, host: str = "127.0.0.1", port: int = 8765, ready=None,
          max_message_bytes: int = MAX_MESSAGE_BYTES) -> None:
    """Serve ``policy`` until interrupted (``ready``, if given, is called with the server once listening)."""
    from websockets.sync.server import serve as ws_serve

    def handler(ws):
        ws.send(pack(policy.metadata()))
        for message in ws:
            request_id = None
            try:
                req = unpack(message)
                request_id = req.get("id")
                if req.get("cmd") == "reset":
                    policy.reset(int(req["num_envs"]), req.get("keys"))
                    ws.send(pack({"id": request_id, "ok": True}))
                elif req.get("cmd") == "act":
                    ws.send(pack({"id": request_id, "action": np.asarray(policy.act(req["obs"]), dtype=np.float32)}))
                else:
                    ws.send(pack({"id": request_id,
                                  "error": f"unknown command {req.get('cmd')!r}; expected 'reset' or 'act'"}))
            except Exception as e:  # the client gets the error text, the server keeps serving
                ws.send(pack({"id": request_id, "error": f"{type(e).__name__}: {e}"}))

    with ws_serve(handler, host, port, max_size=max_message_bytes) as server:
        if ready is not None:
            ready(server)
        server.serve_forever()


class RemotePolicy(Policy):
    """A policy served elsewhere. Every call has a deadline, replies are matched to requests by id, and a
    lost connection is reopened (``reconnect_attempts`` tries, backoff doubling from ``backoff_s``)."""

    def __init__(self, uri: str, timeout: float = 30.0, max_message_bytes: int = MAX_MESSAGE_BYTES,
                 reconnect_attempts: int = 3, backoff_s: float = 0.5):
        self.uri, self.timeout, self.max_message_bytes = uri, timeout, max_message_bytes
        self.reconnect_attempts, self.backoff_s = reconnect_attempts, backoff_s
        self._ids = itertools.count(1)
        self._ws = None
        meta = self._connect()
        self.server_metadata = meta
        self.name = str(meta.get("name", "remote"))
        self.obs_mode = meta["obs_mode"]
        self.control_mode = meta["control_mode"]
        self.action_dim = int(meta["action_dim"])

    def _connect(self) -> dict:
        from websockets.sync.client import connect

        try:
            self._ws = connect(self.uri, open_timeout=self.timeout, max_size=self.max_message_bytes)
            meta = unpack(self._ws.recv(timeout=self.timeout))
        except (OSError, TimeoutError) as e:
            self._ws = None
            raise ConnectionError(f"cannot reach the policy server at {self.uri}: {e}") from None
        except Exception as e:
            self._ws = None
            raise ConnectionError(f"the policy server at {self.uri} sent no valid metadata: {type(e).__name__}: {e}") from None
        if not isinstance(meta, dict) or not {"obs_mode", "control_mode", "action_dim"} <= set(meta):
            self._ws = None
            raise ConnectionError(f"the policy server at {self.uri} sent no valid metadata: {meta!r:.200}")
        return meta

    def _reconnect(self) -> None:
        delay = self.backoff_s
        for attempt in range(self.reconnect_attempts):
            try:
                meta = self._connect()
            except ConnectionError:
                if attempt == self.reconnect_attempts - 1:
                    raise
                time.sleep(delay)
                delay *= 2
                continue
            if meta != self.server_metadata:  # another policy answers there now: never mix the two
                self.close()
                raise ConnectionError(f"the policy server at {self.uri} came back as another policy: "
                                      f"{meta!r:.200} (was {self.server_metadata!r:.200})")
            return

    def _call(self, request: dict, retry_on_reconnect: bool):
        if self._ws is None:
            self._reconnect()
            retry_on_reconnect = True  # the request was never sent
        request = dict(request, id=next(self._ids))
        data = pack(request)
        if len(data) > self.max_message_bytes:
            raise ValueError(f"a {request['cmd']} request of {len(data)} bytes exceeds max_message_bytes "
                             f"({self.max_message_bytes})")
        try:
            return self._exchange(request["id"], data)
        except ConnectionError:
            self._drop()
            if not retry_on_reconnect:
                raise
            self._reconnect()
            return self._exchange(request["id"], data)

    def _exchange(self, request_id: int, data: bytes):
        from websockets.exceptions import ConnectionClosed

        deadline = time.monotonic() + self.timeout
        try:
            self._ws.send(data)
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                raw = self._ws.recv(timeout=left)
                try:
                    reply = unpack(raw)
                except Exception as e:
                    raise ProtocolError(f"the policy server at {self.uri} sent a reply that is not msgpack "
                                        f"({type(e).__name__})") from None
                if not isinstance(reply, dict):
                    raise ProtocolError(f"the policy server at {self.uri} sent a {type(reply).__name__}, not a reply")
                if reply.get("id") == request_id:
                    break  # replies with other ids answer requests that already timed out: discarded
        except TimeoutError:
            raise TimeoutError(f"the policy server at {self.uri} did not answer within {self.timeout} s") from None
        except ConnectionClosed as e:
            raise ConnectionError(f"the connection to the policy server at {self.uri} closed: {e}") from None
        except OSError as e:
            raise ConnectionError(f"the policy server at {self.uri} failed: {type(e).__name__}: {e}") from None
        if "error" in reply:
            raise RuntimeError(f"the policy server at {self.uri} reported: {reply['error']}")
        return reply

    def _drop(self) -> None:
        try:
            if self._ws is not None:
                self._ws.close()
        except Exception:
            pass
        self._ws = None

    def reset(self, num_envs: int, keys=None) -> None:
        self._call({"cmd": "reset", "num_envs": num_envs, "keys": [int(k) for k in keys] if keys is not None else None},
                   retry_on_reconnect=True)

    def act(self, obs) -> np.ndarray:
        reply = self._call({"cmd": "act", "obs": obs}, retry_on_reconnect=False)
        if "action" not in reply:
            raise ProtocolError(f"the policy server at {self.uri} answered act without an action")
        return reply["action"]

    def metadata(self) -> dict:
        return dict(super().metadata(), server=self.server_metadata)

    def close(self) -> None:
        self._drop()
