"""Fault injection for remote policies: a server that hangs once, replies late, drops the connection,
sends garbage, sends an oversized frame or lies about request ids. Each case ends in a clean retry or an
error (which the evaluator records as that trial's failure), never in a wrong action."""

import threading
import time

import numpy as np
import pytest

from unidex_bench.evaluation.remote import ProtocolError, RemotePolicy, pack, unpack

META = dict(name="faulty", obs_mode="state", control_mode="pd_wrist_fingertip_residual", action_dim=2)


def answer(req):
    """The correct action: the request id in every component, so a wrong reply is visible."""
    return {"id": req["id"], "action": np.full((1, 2), float(req["id"]), np.float32)}


def serve_in_thread(handler):
    """(uri, server) of a websocket server running ``handler(ws)`` for each connection."""
    from websockets.sync.server import serve

    box, ready = {}, threading.Event()

    def run():
        with serve(handler, "127.0.0.1", 0, max_size=2**24) as server:
            box["server"] = server
            ready.set()
            server.serve_forever()

    threading.Thread(target=run, daemon=True).start()
    assert ready.wait(10)
    return f"ws://127.0.0.1:{box['server'].socket.getsockname()[1]}", box["server"]


def start(behaviour):
    """A websocket server whose handler calls ``behaviour(ws, request, n)`` for the n-th request overall."""
    count = {"n": 0}

    def handler(ws):
        ws.send(pack(META))
        for message in ws:
            req = unpack(message)
            count["n"] += 1
            if req["cmd"] == "reset":
                ws.send(pack({"id": req["id"], "ok": True}))
            else:
                behaviour(ws, req, count["n"])

    return serve_in_thread(handler)


def check(action, expected_id):
    assert np.array_equal(action, np.full((1, 2), float(expected_id), np.float32))


def test_a_server_that_hangs_once_and_replies_late_never_answers_the_wrong_request():
    def behaviour(ws, req, n):
        if n == 2:  # the first act: answered only after the client gave up on it
            time.sleep(1.5)
        ws.send(pack(answer(req)))

    uri, server = start(behaviour)
    policy = RemotePolicy(uri, timeout=1.0)
    policy.reset(1)
    with pytest.raises(TimeoutError, match="did not answer within 1.0 s"):
        policy.act({"x": np.zeros((1, 1))})
    check(policy.act({"x": np.zeros((1, 1))}), 3)  # the late reply to request 2 arrives first: discarded
    check(policy.act({"x": np.zeros((1, 1))}), 4)
    server.shutdown()


def test_a_dropped_connection_fails_the_act_and_reconnects_for_the_next_reset():
    def behaviour(ws, req, n):
        if n == 2:
            ws.close()
            return
        ws.send(pack(answer(req)))

    uri, server = start(behaviour)
    policy = RemotePolicy(uri, timeout=2.0, backoff_s=0.05)
    policy.reset(1)
    with pytest.raises(ConnectionError, match="closed"):
        policy.act({"x": np.zeros((1, 1))})
    policy.reset(1)  # reopens the connection
    action = policy.act({"x": np.zeros((1, 1))})
    assert action.shape == (1, 2) and action[0, 0] > 2
    server.shutdown()


@pytest.mark.parametrize("reply, error", [
    (b"\xc1\xc1 not msgpack", ProtocolError),
    (pack([1, 2, 3]), ProtocolError),
    (b"x" * (2**20 + 10), ConnectionError),  # beyond the client's frame bound
])
def test_garbage_and_oversized_replies_raise_and_the_next_episode_recovers(reply, error):
    def behaviour(ws, req, n):
        ws.send(reply if n == 2 else pack(answer(req)))

    uri, server = start(behaviour)
    policy = RemotePolicy(uri, timeout=2.0, max_message_bytes=2**20, backoff_s=0.05)
    policy.reset(1)
    with pytest.raises(error):
        policy.act({"x": np.zeros((1, 1))})
    policy.reset(1)
    action = policy.act({"x": np.zeros((1, 1))})
    assert action[0, 0] >= 4
    server.shutdown()


def test_a_reply_with_another_id_is_never_taken_for_the_answer():
    def behaviour(ws, req, n):
        ws.send(pack(dict(answer(req), id=req["id"] + 100)))  # lies about which request it answers

    uri, server = start(behaviour)
    policy = RemotePolicy(uri, timeout=0.5)
    policy.reset(1)
    with pytest.raises(TimeoutError):
        policy.act({"x": np.zeros((1, 1))})
    server.shutdown()


def test_an_oversized_request_is_refused_before_sending():
    uri, server = start(lambda ws, req, n: ws.send(pack(answer(req))))
    policy = RemotePolicy(uri, timeout=2.0, max_message_bytes=2**16)
    with pytest.raises(ValueError, match="exceeds max_message_bytes"):
        policy.act({"x": np.zeros((1, 2**15))})
    server.shutdown()


def test_through_the_evaluator_each_server_fault_fails_its_own_trial_with_the_reason():
    """A ``ws://`` submission scored by ``evaluate``: a server that answers one trial with the wrong shape,
    NaN, inf, another request's id, garbage, late or not at all, drops the connection or comes back as
    another policy fails that trial (and, for the last, every later one) with the reason named; a trial
    it answers correctly runs, and huge finite actions are clipped to the action space and counted."""
    import tempfile
    from pathlib import Path

    from unidex_bench.evaluation.protocol import trial_key, trials
    from unidex_bench.evaluation.runner import evaluate

    secret = b"this test's trial-key secret"
    ts = trials(["005_tomato_soup_can"], 1, 11)
    order = ("ok", "shape", "nan", "inf", "huge", "late", "other_id", "garbage", "drop", "another", "after_another")
    fault_of = {trial_key(secret, t.seed): f for f, t in zip(order, ts)}
    meta = dict(name="faulty", obs_mode="state", control_mode="pd_wrist_fingertip_residual", action_dim=18)
    state = {"fault": None, "came_back_as_another": False}

    def handler(ws):
        ws.send(pack(dict(meta, name="another") if state["came_back_as_another"] else meta))
        for message in ws:
            req = unpack(message)
            if req["cmd"] == "reset":
                state["fault"] = fault_of.get(req["keys"][0])
                ws.send(pack({"id": req["id"], "ok": True}))
                continue
            n, f = req["obs"].shape[0], state["fault"]
            action = {"shape": np.zeros((n, 5)), "nan": np.full((n, 18), np.nan), "inf": np.full((n, 18), np.inf),
                      "huge": np.full((n, 18), 1e30)}.get(f, np.zeros((n, 18)))
            if f == "late":
                time.sleep(1.5)
            if f == "other_id":
                req = dict(req, id=req["id"] + 1000)
            if f == "garbage":
                ws.send(b"\xc1 not msgpack")
                continue
            if f in ("drop", "another"):
                state["came_back_as_another"] = f == "another"
                ws.close()
                return
            ws.send(pack({"id": req["id"], "action": np.asarray(action, np.float32)}))

    uri, server = serve_in_thread(handler)
    policy = RemotePolicy(uri, timeout=1.0, backoff_s=0.05)
    with tempfile.TemporaryDirectory() as tmp:
        recs = evaluate(policy, ts, Path(tmp) / "records.jsonl", workers=1, progress=False, key_secret=secret)
    server.shutdown()
    got = {f: recs[t.key] for f, t in zip(order, ts)}
    errors = {f: r["error"] or "" for f, r in got.items()}
    assert errors["ok"] == "" and errors["huge"] == "" and got["huge"]["out_of_range_actions"] == got["huge"]["steps"] > 0
    assert "shape" in errors["shape"] and "NaN or inf" in errors["nan"] and "NaN or inf" in errors["inf"]
    assert "did not answer within 1.0 s" in errors["late"] and "did not answer within 1.0 s" in errors["other_id"]
    assert "not msgpack" in errors["garbage"] and "closed" in errors["drop"] and "closed" in errors["another"]
    assert "came back as another policy" in errors["after_another"]
    assert not any(r["success_once"] for f, r in got.items() if f not in ("ok", "huge"))
