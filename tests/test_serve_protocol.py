"""The wire protocol: numpy arrays through msgpack, and the validation of every request field."""

from __future__ import annotations

import subprocess
import sys

import msgpack
import numpy as np
import pytest

from robobert.policy.configuration import PolicyConfig
from robobert.policy.session import History, Session
from robobert.serve import protocol as P
from robobert.serve.session import RobotSession


def obs(k=1, h=20, w=30, cams=("rgb_static",), dtype=np.uint8, **extra):
    images = {c: np.zeros((k, h, w, 3), dtype) for c in cams}
    return {"images": images, **extra}


def test_arrays_round_trip_bit_exactly():
    msg = {"type": "infer", "a": np.arange(24, dtype=np.float32).reshape(2, 3, 4),
           "b": np.random.default_rng(0).integers(0, 255, (5, 6, 3), dtype=np.uint8), "c": np.float64(2.5)}
    out = P.decode(P.encode(msg))
    assert out["a"].dtype == np.float32 and out["a"].shape == (2, 3, 4)
    np.testing.assert_array_equal(out["a"], msg["a"])
    np.testing.assert_array_equal(out["b"], msg["b"])
    assert out["c"] == 2.5


def test_object_arrays_are_never_sent():
    with pytest.raises(TypeError, match="dtype object"):
        P.encode({"x": np.array([{"a": 1}], dtype=object)})


@pytest.mark.parametrize("payload, match", [
    (b"\xc1\xc1\xc1", "not a valid msgpack"),
    (b"\x91" * 200000 + b"\xc0", "StackError"),            # nesting bomb
    (b"\xdd\xff\xff\xff\xff", "max_array_len"),           # claims 4 billion items
    (b"\xc6\xff\xff\xff\xff", "incomplete"),              # claims a 4 GiB binary
    (msgpack.packb([1, 2, 3]), "must be a map"),
    (msgpack.packb({"x": {"__ndarray__": {"dtype": "object", "shape": [1], "data": b"\0"}}}), "not allowed"),
    (msgpack.packb({"x": {"__ndarray__": {"dtype": "uint8", "shape": [10], "data": b"\0"}}}), "needs 10 bytes"),
    (msgpack.packb({"x": {"__ndarray__": {"dtype": "uint8", "shape": [-1], "data": b""}}}), "non-negative"),
    (msgpack.packb({"x": {"__ndarray__": {"dtype": "uint8", "shape": [1], "data": b"\0", "evil": 1}}}), "exactly"),
])
def test_malformed_payloads_are_protocol_errors(payload, match):
    with pytest.raises(P.ProtocolError, match=match) as e:
        P.decode(payload)
    assert e.value.code == P.BAD_MESSAGE


def test_size_limit_and_text_frames():
    with pytest.raises(P.ProtocolError) as e:
        P.decode(b"\x80" * 2000, max_bytes=1000)
    assert e.value.code == P.TOO_LARGE
    with pytest.raises(P.ProtocolError, match="binary"):
        P.decode("hello")


@pytest.mark.parametrize("msg, match", [
    ({"type": "launch"}, "unknown request type"),
    ({"type": "ping", "admin": True}, "unknown field"),
    ({"type": "infer"}, "needs an 'observation'"),
    ({"type": "infer", "observation": obs(dtype=np.float32)}, "must be uint8"),
    ({"type": "infer", "observation": {"images": {"rgb_static": np.zeros((20, 30, 4), np.uint8)}}}, "channel-last"),
    ({"type": "infer", "observation": {"images": {"rgb_static": np.zeros((30, 3), np.uint8)}}}, "dimensions"),
    ({"type": "infer", "observation": obs(k=3)}, "at most n_obs_steps=2"),
    ({"type": "infer", "observation": obs(k=2, timestamps=np.array([1.0, 1.0]))}, "must increase"),
    ({"type": "infer", "observation": obs(proprio=np.array([np.nan, 1.0]))}, "NaN"),
    ({"type": "infer", "observation": obs(depth=1)}, "unknown field"),
    ({"type": "infer", "observation": obs(), "instruction": 5}, "must be a string"),
    ({"type": "infer", "observation": obs(), "instruction": "x" * 5000}, "characters"),
    ({"type": "act", "observation": obs(k=2)}, "exactly one frame"),
    ({"type": "hello", "protocol": 99}, "not supported"),
    ({"type": "hello", "control_period": -1}, "control_period"),
    ({"type": "ping", "id": "seven"}, "'id' must be an integer"),
])
def test_requests_are_validated(msg, match):
    with pytest.raises(P.ProtocolError, match=match) as e:
        P.parse_request(P.decode(P.encode(msg)), max_frames=2)
    assert e.value.code == P.BAD_REQUEST


def test_valid_request_parses_single_and_multi_frame():
    req = P.parse_request(P.decode(P.encode({"type": "infer", "id": 4, "instruction": "  open the drawer ",
                                             "observation": obs(timestamps=3.0)})), max_frames=2)
    assert req.id == 4 and req.instruction == "open the drawer"
    assert req.observation.images["rgb_static"].shape == (1, 20, 30, 3)
    np.testing.assert_array_equal(req.observation.timestamps, [3.0])


SPEC = PolicyConfig(cameras=("rgb_static", "rgb_gripper"), action_dim=7, n_obs_steps=2, horizon=8, n_action_steps=4)


def parsed(**kw):
    return P.parse_observation(obs(cams=("rgb_static", "rgb_gripper"), **kw), max_frames=2)


def test_session_checks_cameras_and_sizes():
    s = RobotSession(SPEC, control_period=0.1)
    with pytest.raises(P.ProtocolError, match="missing camera"):
        s.add(P.parse_observation(obs(cams=("rgb_static",)), max_frames=2))
    with pytest.raises(P.ProtocolError, match="unknown camera"):
        s.add(P.parse_observation(obs(cams=("rgb_static", "rgb_gripper", "depth")), max_frames=2))
    with pytest.raises(P.ProtocolError, match="no proprioception"):
        s.add(parsed(proprio=np.zeros(3, np.float32)))
    s.add(parsed(timestamps=1.0))
    with pytest.raises(P.ProtocolError, match="started with 20x30"):
        s.add(P.parse_observation(obs(h=40, cams=("rgb_static", "rgb_gripper")), max_frames=2))


def test_session_history_pads_dedups_and_stamps():
    s = RobotSession(SPEC, control_period=0.1)
    first = obs(cams=("rgb_static", "rgb_gripper"), timestamps=5.0)
    first["images"]["rgb_static"][:] = 1
    s.add(P.parse_observation(first, max_frames=2))
    images, proprio, t = s.window()
    assert images["rgb_static"].shape == (2, 20, 30, 3) and proprio is None and t == 5.0
    assert (images["rgb_static"] == 1).all()  # the start is padded with the first frame
    two = obs(k=2, cams=("rgb_static", "rgb_gripper"), timestamps=np.array([5.0, 5.1]))
    two["images"]["rgb_static"][0] = 9  # re-sent frame at t=5.0: skipped
    two["images"]["rgb_static"][1] = 2
    s.add(P.parse_observation(two, max_frames=2))
    images, _, t = s.window()
    assert t == 5.1 and images["rgb_static"][0, 0, 0, 0] == 1 and images["rgb_static"][1, 0, 0, 0] == 2
    np.testing.assert_allclose(s.timestamps_for(t, 3), [5.1, 5.2, 5.3])
    s.reset("new task")
    assert not s.history and s.instruction == "new task"


def test_one_history_pads_the_episode_start_for_the_policy_and_the_server():
    h = History(3)
    h.push("a")
    assert list(h) == ["a", "a", "a"]  # the first frame fills the window
    h.push("b")
    h.push("c")
    h.push("d")
    assert list(h) == ["b", "c", "d"] and h.maxlen == 3
    h.clear()
    h.push("e")
    assert list(h) == ["e", "e", "e"]  # a new episode is padded again
    with pytest.raises(ValueError, match="n_obs_steps"):
        History(0)
    assert isinstance(RobotSession(SPEC, control_period=0.1).history, History)
    assert isinstance(Session(2).frames, History)


def test_session_serves_from_the_policy_config_and_describes_it():
    from robobert.serve.session import policy_info

    info = policy_info(SPEC, {"rgb_static": (20, 30)})
    assert info == {"cameras": ["rgb_static", "rgb_gripper"], "action_dim": 7, "n_obs_steps": 2, "horizon": 8,
                    "n_action_steps": 4, "proprio_dim": 0, "proprio_indices": [], "gripper_index": -1,
                    "image_sizes": {"rgb_static": [20, 30]}}
    s = RobotSession(SPEC.replace(n_obs_steps=3), control_period=0.1)
    s.add(parsed(timestamps=1.0))
    assert s.window()[0]["rgb_static"].shape == (3, 20, 30, 3)  # To read from the config


def test_client_imports_without_torch():
    code = ("import sys, robobert.client; "
            "assert 'torch' not in sys.modules, sorted(m for m in sys.modules if m.startswith('torch'))")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
