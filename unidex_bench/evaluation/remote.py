"""Remote policies over a websocket with msgpack-encoded arrays (the openpi pattern, no pickle).

Protocol: on connect the server sends its metadata (name, obs_mode, control_mode, action_dim). The
client then sends {"cmd": "reset", "num_envs", "seeds"} or {"cmd": "act", "obs": ...} and gets back
{"ok": true} / {"action": array} or {"error": text}. Arrays travel as {"__ndarray__", dtype, shape}.
"""

from __future__ import annotations

import numpy as np
import msgpack

from unidex_bench.evaluation.policy import Policy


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


def serve(policy: Policy, host: str = "127.0.0.1", port: int = 8765, ready=None) -> None:
    """Serve ``policy`` until interrupted (``ready``, if given, is called with the server once listening)."""
    from websockets.sync.server import serve as ws_serve

    def handler(ws):
        ws.send(pack(policy.metadata()))
        for message in ws:
            try:
                req = unpack(message)
                if req.get("cmd") == "reset":
                    policy.reset(int(req["num_envs"]), req.get("seeds"))
                    ws.send(pack({"ok": True}))
                elif req.get("cmd") == "act":
                    ws.send(pack({"action": np.asarray(policy.act(req["obs"]), dtype=np.float32)}))
                else:
                    ws.send(pack({"error": f"unknown command {req.get('cmd')!r}; expected 'reset' or 'act'"}))
            except Exception as e:  # the client gets the error text, the server keeps serving
                ws.send(pack({"error": f"{type(e).__name__}: {e}"}))

    with ws_serve(handler, host, port, max_size=2**26) as server:
        if ready is not None:
            ready(server)
        server.serve_forever()


class RemotePolicy(Policy):
    """A policy served elsewhere; every call has a timeout and server errors raise with their text."""

    def __init__(self, uri: str, timeout: float = 30.0):
        from websockets.sync.client import connect

        self.uri, self.timeout = uri, timeout
        try:
            self._ws = connect(uri, open_timeout=timeout, max_size=2**26)
            meta = unpack(self._ws.recv(timeout=timeout))
        except (OSError, TimeoutError) as e:
            raise ConnectionError(f"cannot reach the policy server at {uri}: {e}") from None
        self.name = str(meta.get("name", "remote"))
        self.obs_mode = meta["obs_mode"]
        self.control_mode = meta["control_mode"]
        self.action_dim = int(meta["action_dim"])

    def _call(self, request: dict):
        try:
            self._ws.send(pack(request))
            reply = unpack(self._ws.recv(timeout=self.timeout))
        except TimeoutError:
            raise TimeoutError(f"the policy server at {self.uri} did not answer within {self.timeout} s") from None
        except Exception as e:
            raise ConnectionError(f"the policy server at {self.uri} failed: {type(e).__name__}: {e}") from None
        if "error" in reply:
            raise RuntimeError(f"the policy server at {self.uri} reported: {reply['error']}")
        return reply

    def reset(self, num_envs: int, seeds=None) -> None:
        self._call({"cmd": "reset", "num_envs": num_envs, "seeds": list(seeds) if seeds is not None else None})

    def act(self, obs) -> np.ndarray:
        return self._call({"cmd": "act", "obs": obs})["action"]

    def close(self) -> None:
        self._ws.close()
