"""The policy server in-process: chunks equal the policy's own prediction, bad requests get error
replies while the server keeps serving, the act queue, batching across robots, latency-aware client."""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from robobert.client import ChunkedController, PolicyClient, ServerError
from robobert.serve import protocol as P
from robobert.serve.config import ServeConfig
from robobert.serve.engine import InferenceEngine, _Job
from robobert.serve.server import BackgroundServer

torch.set_num_threads(1)


def _binarized(actions: np.ndarray) -> np.ndarray:
    """The last (gripper) dimension set to -1 / +1 by its sign, 0 counting as open."""
    out = actions.copy()
    out[..., -1] = np.where(out[..., -1] < 0, -1.0, 1.0)
    return out


def make_checkpoint(folder: Path) -> Path:
    """A micro RoboBERT policy (random weights, a tiny BERT) with action statistics, saved to ``folder``."""
    from robobert.policy import RoboBERTPolicy
    from robobert.policy.testing import make_tiny_bert, micro_config

    bert = make_tiny_bert(folder.parent / f"{folder.name}_bert")
    torch.manual_seed(0)
    policy = RoboBERTPolicy(micro_config(text_encoder_path=bert))
    policy.set_action_stats({"min": -np.ones(7), "max": np.ones(7), "mean": np.zeros(7), "std": np.ones(7)})
    policy.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    from robobert.policy import RoboBERTPolicy

    return RoboBERTPolicy.from_pretrained(make_checkpoint(tmp_path_factory.mktemp("serve") / "ckpt"))


def frame(rng, size=(40, 40), wrist=(24, 24)):
    return {"rgb_static": rng.integers(0, 255, (*size, 3), dtype=np.uint8),
            "rgb_gripper": rng.integers(0, 255, (*wrist, 3), dtype=np.uint8)}


def test_chunk_is_the_policys_receding_horizon_with_timestamps(policy):
    rng = np.random.default_rng(0)
    f = frame(rng)
    cfg = ServeConfig(port=0, seed=123, control_period=0.05)
    with BackgroundServer(policy, cfg) as srv, PolicyClient(srv.url, instruction="open the drawer") as client:
        assert client.spec["cameras"] == ["rgb_static", "rgb_gripper"] and client.info["chunk_length"] == 4
        chunk = client.infer(f, timestamps=10.0)
    window = {c: torch.from_numpy(np.stack([f[c], f[c]]))[None] for c in f}  # start padded with the first frame
    ref = policy.predict_chunk(window, "open the drawer", generator=torch.Generator().manual_seed(123))
    To, Ta = policy.config.n_obs_steps, policy.config.n_action_steps
    expected = _binarized(ref[0, To - 1:To - 1 + Ta].numpy())
    np.testing.assert_allclose(chunk.actions, expected, atol=1e-5)
    assert set(np.unique(chunk.actions[:, -1])) <= {-1.0, 1.0}
    np.testing.assert_allclose(chunk.timestamps, 10.0 + 0.05 * np.arange(Ta))
    assert chunk.obs_timestamp == 10.0


def test_bad_requests_get_error_replies_and_the_server_keeps_serving(policy):
    rng = np.random.default_rng(1)
    good = frame(rng)
    cfg = ServeConfig(port=0, token="s3cret", max_message_bytes=64 * 1024, transport_limit_factor=4)
    with BackgroundServer(policy, cfg) as srv:
        with pytest.raises(ServerError) as e:
            PolicyClient(srv.url).connect()  # no token
        assert e.value.code == P.UNAUTHORIZED
        with pytest.raises(ServerError) as e:
            PolicyClient(srv.url, token="guess").connect()
        assert e.value.code == P.UNAUTHORIZED
        with PolicyClient(srv.url, token="s3cret", instruction="open the drawer") as c:
            cases = [
                (b"\x00garbage\xff" * 10, P.BAD_MESSAGE, ""),
                ("text frame", P.BAD_MESSAGE, "binary"),
                (P.encode({"type": "infer", "observation": {"images": {**good, "rgb_static": good["rgb_static"][:, :, :2]}}}),
                 P.BAD_REQUEST, "channel-last"),
                (P.encode({"type": "infer", "observation": {"images": {**good, "rgb_static": good["rgb_static"].astype(np.float32)}}}),
                 P.BAD_REQUEST, "uint8"),
                (P.encode({"type": "infer", "observation": {"images": {"rgb_static": good["rgb_static"]}}}),
                 P.BAD_REQUEST, "missing camera"),
                (P.encode({"type": "infer", "observation": {"images": good}, "sudo": True}), P.BAD_REQUEST, "unknown field"),
                (P.encode({"type": "infer", "observation": {"images": good, "proprio": np.zeros(3, np.float32)}}),
                 P.BAD_REQUEST, "no proprioception"),
                (P.encode({"type": "infer", "observation": {"images": {**good, "rgb_static": np.zeros((150, 150, 3), np.uint8)}}}),
                 P.TOO_LARGE, "over the limit"),
            ]
            for payload, code, text in cases:
                with pytest.raises(ServerError) as e:
                    c.send_raw(payload)
                assert e.value.code == code and text in e.value.message, (code, e.value)
                assert c.infer(good).actions.shape == (4, 7)  # the same connection still works
            assert srv.server.errors_sent >= len(cases) + 2
        # a frame over the transport limit closes that connection only
        with PolicyClient(srv.url, token="s3cret") as c:
            with pytest.raises(Exception):
                c.send_raw(b"\x00" * (5 * 64 * 1024))
        with PolicyClient(srv.url, token="s3cret", instruction="open the drawer") as c:
            assert c.infer(good).actions.shape == (4, 7)
            assert c.ping() > 0


def test_requests_before_hello_and_without_instruction_are_refused(policy):
    from websockets.sync.client import connect

    good = frame(np.random.default_rng(2))
    with BackgroundServer(policy, ServeConfig(port=0)) as srv:
        with connect(srv.url) as ws:
            ws.send(P.encode({"type": "infer", "observation": {"images": good}}))
            reply = P.decode(ws.recv(timeout=30))
            assert reply["type"] == "error" and reply["code"] == P.UNAUTHORIZED
        with PolicyClient(srv.url) as c:
            with pytest.raises(ServerError, match="no instruction"):
                c.infer(good)
            assert c.infer(good, instruction="close the drawer").actions.shape == (4, 7)


def test_act_serves_the_server_side_queue_and_replans_on_new_instruction(policy):
    rng = np.random.default_rng(3)
    with BackgroundServer(policy, ServeConfig(port=0)) as srv, PolicyClient(srv.url, instruction="open the drawer") as c:
        replans = []
        dt = c.control_period
        for i in range(6):
            r = c.request({"type": "act", "observation": c.observation(frame(rng), timestamps=i * dt)})
            replans.append(r["replanned"])
            assert r["action"].shape == (7,) and r["action"][-1] in (-1.0, 1.0) and r["dropped"] == 0
            assert abs(r["timestamp"] - i * dt) < 1e-9
        assert replans == [True, False, False, False, True, False]  # Ta = 4
        # the robot skipped two ticks: the queued actions due at 6 and 7 dt are stale at 8 dt, so the
        # server drops them and plans anew from the frame at 8 dt
        r = c.request({"type": "act", "observation": c.observation(frame(rng), timestamps=8 * dt)})
        assert r["dropped"] == 2 and r["replanned"] and abs(r["timestamp"] - 8 * dt) < 1e-9
        r = c.request({"type": "act", "instruction": "turn on the led",
                       "observation": c.observation(frame(rng), timestamps=9 * dt)})
        assert r["replanned"] and r["instruction"] == "turn on the led"
        c.reset()
        assert srv.server.sessions[c.info["session"]].history.maxlen == 2
        assert not srv.server.sessions[c.info["session"]].history


def test_engine_batches_different_robots_in_order(policy):
    rng = np.random.default_rng(4)
    windows = [{c: np.stack([v, v]) for c, v in frame(rng).items()} for _ in range(3)]
    sentences = ["open the drawer", "turn on the led", "push the red block left"]
    engine = InferenceEngine(policy, ServeConfig(seed=7))
    jobs = [_Job(w, None, s, None) for w, s in zip(windows, sentences)]
    got = engine._run(jobs)
    batch = {c: torch.from_numpy(np.stack([w[c] for w in windows])) for c in windows[0]}
    ref = policy.predict_chunk(batch, sentences, generator=torch.Generator().manual_seed(7))[:, 1:5].numpy()
    for g, r in zip(got, _binarized(ref)):
        np.testing.assert_allclose(g, r, atol=1e-5)


def test_concurrent_robots_share_forward_passes(policy):
    cfg = ServeConfig(port=0, max_batch=4, batch_wait_s=0.05)
    with BackgroundServer(policy, cfg) as srv:
        errors, shapes = [], []

        def robot(i: int) -> None:
            rng = np.random.default_rng(10 + i)
            try:
                with PolicyClient(srv.url, instruction="open the drawer") as c:
                    for k in range(3):
                        shapes.append(c.infer(frame(rng), timestamps=float(k)).actions.shape)
            except Exception as e:  # reported below
                errors.append(e)

        threads = [threading.Thread(target=robot, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert not errors and shapes == [(4, 7)] * 12
        assert srv.server.engine.requests_run == 12
        assert srv.server.engine.batches_run < 12  # some requests ran together


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_controller_drops_passed_actions_and_requests_ahead(policy):
    rng = np.random.default_rng(5)
    clock = FakeClock()
    with BackgroundServer(policy, ServeConfig(port=0, control_period=0.1)) as srv, \
            PolicyClient(srv.url, instruction="open the drawer") as c:
        infer = c.infer

        def infer_20ms(*args, **kwargs):  # the round trip the controller plans with, pinned at 20 ms so
            return dataclasses.replace(infer(*args, **kwargs), round_trip_s=0.02)  # the test needs no fast machine

        c.infer = infer_20ms
        ctl = ChunkedController(c, clock=clock, asynchronous=True, margin_s=0.0)
        ctl.observe(frame(rng), t=0.0)
        first = ctl.action(0.0)  # nothing queued: blocks for the first chunk (actions due at 0, .1, .2, .3)
        assert first.shape == (7,) and ctl.stats["blocked"] == 1 and ctl.stats["chunks"] == 1
        ctl._wait()  # an early refill may already have been sent (the round trip is known now)
        ctl.reset("open the drawer")
        ctl.observe(frame(rng), t=1.0)
        ctl.asynchronous = False
        ctl.action(1.0)  # due 1.0 -> queue holds 1.1, 1.2, 1.3
        dropped = ctl.stats["dropped"]
        ctl.action(1.24)  # 1.1 has passed (dropped); 1.2 is the action nearest to 1.24
        assert ctl.stats["dropped"] == dropped + 1
        assert len(ctl._queue) == 1 and abs(ctl._queue[0][0] - 1.3) < 1e-9
        ctl.observe(frame(rng), t=1.56)
        ctl.action(1.56)  # 1.3 has passed too: the queue is dry, a new chunk is planned from the frame at 1.56
        assert ctl.stats["dropped"] == dropped + 2 and ctl.stats["chunks"] == 3
        assert abs(ctl._queue[0][0] - 1.66) < 1e-9
        # asynchronous: with the queue about to run dry, the next chunk is requested in the background
        ctl.asynchronous = True
        ctl.reset("open the drawer")
        ctl.observe(frame(rng), t=2.0)
        ctl.action(2.0)  # blocking first chunk: 2.0 .. 2.3
        blocked = ctl.stats["blocked"]
        ctl.observe(frame(rng), t=2.1)
        ctl.action(2.1)  # 0.2 s left: more than a round trip + a period, no request yet
        assert ctl._inflight is None and ctl.stats["chunks"] == 4
        ctl.observe(frame(rng), t=2.2)
        ctl.action(2.2)  # 0.1 s left: the next chunk is requested in the background
        assert ctl._inflight is not None or ctl.stats["chunks"] == 5
        ctl._wait()
        assert ctl.stats["chunks"] == 5
        # the refill, planned from the frame at 2.2, replaced what was left (2.3) from 2.2 on
        np.testing.assert_allclose([t for t, _ in ctl._queue], [2.2, 2.3, 2.4, 2.5])
        ctl.observe(frame(rng), t=2.3)
        ctl.action(2.3)
        assert ctl.stats["blocked"] == blocked  # never starved between chunks
        ctl.close()


def test_sessions_beyond_the_limit_are_refused_busy(policy):
    with BackgroundServer(policy, ServeConfig(port=0, max_sessions=1)) as srv:
        with PolicyClient(srv.url, instruction="open the drawer") as first:
            with pytest.raises(ServerError) as e:
                PolicyClient(srv.url).connect()
            assert e.value.code == P.BUSY
            assert first.ping() > 0
        with PolicyClient(srv.url) as again:  # the slot is free once the first robot left
            assert again.info["session"] > 0


@pytest.mark.skipif(__import__("shutil").which("openssl") is None, reason="needs the openssl command")
def test_tls_serves_wss_and_refuses_unverified_or_plain_clients(policy, tmp_path):
    from robobert.serve.testing import self_signed_certificate

    cert, key = self_signed_certificate(tmp_path)
    cfg = ServeConfig(port=0, token="t", tls_cert=str(cert), tls_key=str(key))
    with BackgroundServer(policy, cfg) as srv:
        assert srv.url.startswith("wss://127.0.0.1:")
        with PolicyClient(srv.url, token="t", instruction="open the drawer", ca_file=str(cert)) as c:
            assert c.infer(frame(np.random.default_rng(6))).actions.shape == (4, 7)
        with pytest.raises(Exception, match="CERTIFICATE_VERIFY_FAILED|certificate verify failed"):
            PolicyClient(srv.url, token="t").connect()  # the self-signed certificate is not trusted
        with pytest.raises(Exception):
            PolicyClient(srv.url.replace("wss://", "ws://"), token="t", timeout=5).connect()
        with PolicyClient(srv.url, token="t", ca_file=str(cert)) as c:  # still serving
            assert c.ping() > 0
        # no TLS 1.3 session tickets (they stalled threaded clients' opening handshakes under load)
        import socket
        import ssl

        ctx = ssl.create_default_context(cafile=str(cert))
        with socket.create_connection(("127.0.0.1", srv.server.port), timeout=5) as raw, \
                ctx.wrap_socket(raw, server_hostname="127.0.0.1") as s:
            assert s.version() == "TLSv1.3"
            s.settimeout(0.5)
            with pytest.raises(TimeoutError):  # reads whatever the server sends after the handshake
                s.recv(1)
            assert s.session is None or not s.session.has_ticket
    with pytest.raises(Exception, match="tls_cert and tls_key"):
        ServeConfig(tls_cert=str(cert))


def test_client_waits_for_a_server_that_comes_up_late(policy):
    import socket
    import time

    with socket.socket() as s:  # a free port, nothing listening on it yet
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"ws://127.0.0.1:{port}"
    t0 = time.perf_counter()
    with pytest.raises(OSError) as e:
        PolicyClient(url, token="t", connect_attempts=3, retry_delay=0.05, timeout=5).connect()
    assert "3 connection attempts" in "".join(getattr(e.value, "__notes__", []))
    assert time.perf_counter() - t0 >= 0.1  # it waited between the attempts
    with pytest.raises(ValueError, match="connect_attempts"):
        PolicyClient(url, connect_attempts=0)
    server = BackgroundServer(policy, ServeConfig(port=port, token="t"))
    starter = threading.Timer(0.5, server.start)
    starter.start()
    try:
        with PolicyClient(url, token="t", instruction="open the drawer", connect_attempts=60, retry_delay=0.1) as c:
            assert c.ping() > 0
        with pytest.raises(ServerError) as e:  # an error reply is not retried
            PolicyClient(url, token="wrong", connect_attempts=50, retry_delay=0.1).connect()
        assert e.value.code == P.UNAUTHORIZED
    finally:
        starter.join()
        server.stop()


def test_expected_image_sizes_come_from_the_demonstrations_and_other_sizes_warn(policy, caplog):
    import logging

    from robobert.policy.demonstrations import DemoRecord
    from robobert.serve.engine import expected_camera_sizes
    from robobert.serve.session import RobotSession, policy_info

    record = DemoRecord(camera_sizes={"rgb_static": (40, 40), "rgb_gripper": (24, 24)})
    policy.demonstrations = record
    try:
        sizes = expected_camera_sizes(policy, {})
        assert sizes.sizes == {"rgb_static": (40, 40), "rgb_gripper": (24, 24)} and not sizes.warnings
        assert sizes.notes == ["camera sizes of the policy's demonstrations: rgb_static 40x40, rgb_gripper 24x24"]
        told = expected_camera_sizes(policy, {"rgb_static": (64, 64)})
        assert told.sizes["rgb_static"] == (64, 64) and told.sizes["rgb_gripper"] == (24, 24)
        assert len(told.warnings) == 1 and "trained on 40x40 demonstrations" in told.warnings[0]
        with pytest.raises(ValueError, match="rgb_wrist"):
            expected_camera_sizes(policy, {"rgb_wrist": (8, 8)})
        engine = InferenceEngine(policy, ServeConfig())
        assert policy_info(engine.config, engine.camera_sizes.sizes)["image_sizes"] == {
            "rgb_static": [40, 40], "rgb_gripper": [24, 24]}
    finally:
        policy.demonstrations = None
    assert expected_camera_sizes(policy, {}).notes[0].startswith("the policy has no record of its demonstrations'")
    session = RobotSession(policy.config, 1 / 30, "open the drawer", image_sizes=record.camera_sizes)
    rng = np.random.default_rng(0)
    with caplog.at_level(logging.WARNING, logger="robobert.serve.session"):
        session.add(P.parse_observation({"images": frame(rng)}, max_frames=2))
        assert not caplog.records  # the demonstrations' sizes: nothing to say
        session.reset()
        for _ in range(3):
            session.add(P.parse_observation({"images": frame(rng, size=(64, 64))}, max_frames=2))
    assert len(caplog.records) == 1 and "sends 64x64 images, the policy expects 40x40" in caplog.records[0].message
