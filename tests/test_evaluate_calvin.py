"""``--env calvin`` without CALVIN installed: pyhash's FNV-1 bit for bit, the import order of the
stand-in, the split's cameras and their sizes, the title, the gripper rule, the missing-install errors.

calvin_env and calvin_models are not installable here (not on PyPI); the tests that need a stand-in
for calvin_models' import write a tiny ``calvin_agent`` package into a temporary folder.
"""

from __future__ import annotations

import importlib
import sys
import textwrap

import numpy as np
import pytest

from robobert._optional import MissingDependency
from robobert.evaluate import calvin
from robobert.evaluate.fnv import Fnv1_32, fnv1_32, install_pyhash_stand_in, pyhash_bytes
from robobert.evaluate.rollout import check_action
from robobert.evaluate.runner import EvalConfig, evaluate, report_title

# --- FNV-1 as pyhash 0.9.3 ------------------------------------------------------------------------


def test_fnv1_32_equals_pyhash_reference_values():
    # values printed by a real pyhash 0.9.3 build (and asserted by pyhash's own test suite)
    assert fnv1_32(b"test") == 3698262380
    assert fnv1_32("test") == 3910690890
    assert fnv1_32(b"") == 0 and fnv1_32("") == 0
    assert fnv1_32(b"a") == 0x61
    assert fnv1_32(b"test", b"test") == 660137056  # arguments chain
    assert Fnv1_32()(b"test", seed=3698262380) == 660137056 == Fnv1_32(seed=3698262380)(b"test")
    assert Fnv1_32()() == 0  # no data: the seed itself
    # textbook FNV-1 (offset basis 0x811c9dc5, UTF-8) is what pyhash does NOT compute
    assert fnv1_32(b"test") != 3157003241 and fnv1_32("test") != 3157003241


def _utf16_units(text: str) -> list[int]:
    """UTF-16 code units from the code points, by the definition (not through Python's codec)."""
    units = []
    for cp in map(ord, text):
        assert not 0xD800 <= cp <= 0xDFFF, "lone surrogates are not text"
        if cp < 0x10000:
            units.append(cp)
        else:
            v = cp - 0x10000
            units += [0xD800 + (v >> 10), 0xDC00 + (v & 0x3FF)]
    return units


def _reference_fnv1_32(data: bytes, h: int = 0) -> int:
    for byte in data:
        h = (h * 16777619 % 2**32) ^ byte
    return h


@pytest.mark.parametrize("text", ["grün", "Ωmega", "日本語のテスト", "a🤖b", "𝄞 clef", "dict_values(['x', 1])"])
def test_fnv1_32_hashes_str_as_utf16_code_units(text):
    assert sys.byteorder == "little"  # pyhash hashes native-order UTF-16; all CALVIN machines are little-endian
    units = _utf16_units(text)
    data = b"".join(u.to_bytes(2, "little") for u in units)
    assert len(data) == 2 * len(units) and data[:2] != b"\xff\xfe"  # no byte order mark
    assert pyhash_bytes(text) == data
    assert fnv1_32(text) == _reference_fnv1_32(data)
    assert fnv1_32(text) != _reference_fnv1_32(text.encode("utf-8"))


def test_fnv1_32_surrogate_pairs_and_buffers():
    face = "\U0001F600"
    assert _utf16_units(face) == [0xD83D, 0xDE00]  # one character, two code units, four bytes
    assert pyhash_bytes(face) == b"\x3d\xd8\x00\xde" and fnv1_32(face) == _reference_fnv1_32(b"\x3d\xd8\x00\xde")
    with pytest.raises(UnicodeEncodeError):  # a lone surrogate has no UTF-16 form (pyhash raises too)
        fnv1_32("\ud83d")
    raw = "test".encode("utf-16-le")
    assert fnv1_32(raw) == fnv1_32(bytearray(raw)) == fnv1_32(memoryview(raw)) == fnv1_32("test")
    assert fnv1_32(np.frombuffer(raw, np.uint8)) == 3910690890
    with pytest.raises(ValueError, match="contiguous"):
        fnv1_32(np.arange(8, dtype=np.uint8)[::2])
    with pytest.raises(TypeError, match="str or bytes"):
        fnv1_32(12)


# --- the stand-in and calvin_models' import ------------------------------------------------------


@pytest.fixture
def fake_calvin_models(tmp_path, monkeypatch):
    """A ``calvin_agent`` whose modules import pyhash at module level as calvin_models' do, with the
    real pyhash made unimportable."""
    pkg = tmp_path / "calvin_agent"
    (pkg / "evaluation").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "evaluation" / "__init__.py").write_text("")
    (pkg / "evaluation" / "utils.py").write_text(textwrap.dedent("""
        import pyhash
        hasher = pyhash.fnv1_32()
        SEED_OF_TEST = hasher("test")
    """))
    (pkg / "evaluation" / "multistep_sequences.py").write_text(textwrap.dedent("""
        from calvin_agent.evaluation.utils import hasher
        def get_sequences(total):
            return [({"led": i % 2}, ("open_drawer", "turn_on_led")) for i in range(total)]
    """))
    monkeypatch.setitem(sys.modules, "pyhash", None)  # `import pyhash` raises ImportError
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    yield pkg
    for name in [m for m in sys.modules if m == "calvin_agent" or m.startswith("calvin_agent.")]:
        del sys.modules[name]


def test_stand_in_is_registered_before_calvin_models_imports_pyhash(fake_calvin_models):
    utils, why = calvin.calvin_models("calvin_agent.evaluation.utils")
    assert why == "" and utils.SEED_OF_TEST == 3910690890
    assert sys.modules["pyhash"].fnv1_32 is Fnv1_32
    assert install_pyhash_stand_in() == "stand-in"
    assert calvin.chain_generator() == "calvin_models get_sequences"
    chains = calvin.calvin_chains(3)
    assert [c.index for c in chains] == [0, 1, 2] and chains[1].initial_state == {"led": 1}
    assert chains[0].tasks == ("open_drawer", "turn_on_led")


def test_without_calvin_models_the_project_generator_runs_and_says_why(monkeypatch):
    monkeypatch.setitem(sys.modules, "calvin_agent", None)
    assert calvin.chain_generator().startswith("robobert.evaluate.sequences (calvin_models' generator not importable")
    from robobert.evaluate.sequences import generate_chains

    assert calvin.calvin_chains(10) == generate_chains(10)


def test_real_pyhash_is_kept_when_it_imports(monkeypatch):
    import types

    real = types.ModuleType("pyhash")
    monkeypatch.setitem(sys.modules, "pyhash", real)
    assert install_pyhash_stand_in() == "pyhash" and sys.modules["pyhash"] is real


# --- the gripper rule ------------------------------------------------------------------------------


@pytest.mark.parametrize("value,expected", [(0.0, -1.0), (-0.0, -1.0), (1e-7, 1.0), (-1e-7, -1.0), (0.3, 1.0),
                                            (-5.0, -1.0)])
def test_gripper_maps_as_calvins_env_wrapper(value, expected):
    # calvin_models' CalvinEnvWrapper.step: +1 when the value is above 0, else -1 (0 closes)
    action = check_action(np.array([0.1, 0, 0, 0, 0, 0, value], np.float32), "open_drawer")
    assert action[-1] == expected and action[0] == np.float32(0.1)


# --- the split's cameras, their sizes, the title -----------------------------------------------------

MERGED_CONFIG = """\
cameras:
  static:
    _target_: calvin_env.camera.static_camera.StaticCamera
    name: static
    fov: 10
    width: 200
    height: 200
  gripper:
    _target_: calvin_env.camera.gripper_camera.GripperCamera
    name: gripper
    fov: 75
    width: 84
    height: 84
  tactile:
    _target_: calvin_env.camera.tactile_sensor.TactileSensor
    name: tactile
    width: 120
    height: 160
env:
  _target_: calvin_env.envs.play_table_env.PlayTableSimEnv
  cameras: ${cameras}
  use_egl: true
"""


@pytest.fixture
def split(tmp_path):
    folder = tmp_path / "task_ABC_D" / "validation"
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "merged_config.yaml").write_text(MERGED_CONFIG)
    return folder


def test_split_cameras_and_the_tactile_camera_is_dropped(split, tmp_path):
    cams = calvin.split_cameras(split)
    assert cams == {"rgb_static": (200, 200), "rgb_gripper": (84, 84), "rgb_tactile": (160, 120)}
    assert calvin.select_cameras(cams, ("rgb_static", "rgb_gripper")) == (("rgb_static", "rgb_gripper"), ("rgb_tactile",))
    assert calvin.select_cameras(cams, ("rgb_gripper",)) == (("rgb_gripper",), ("rgb_static", "rgb_tactile"))
    with pytest.raises(ValueError, match=r"rgb_wrist.*the CALVIN split has"):
        calvin.select_cameras(cams, ("rgb_static", "rgb_wrist"))
    with pytest.raises(FileNotFoundError, match="not a CALVIN split folder"):
        calvin.split_cameras(tmp_path)
    broken = tmp_path / "broken"
    (broken / ".hydra").mkdir(parents=True)
    (broken / ".hydra" / "merged_config.yaml").write_text("cameras:\n  static: {name: static, width: 200}\n")
    with pytest.raises(ValueError, match="'static' has no integer height and width"):
        calvin.split_cameras(broken)


def test_camera_sizes_are_checked_against_the_split(split):
    cams = calvin.split_cameras(split)
    calvin.check_camera_sizes({"rgb_static": (200, 200), "rgb_gripper": (84, 84)}, cams)
    with pytest.raises(ValueError) as err:
        calvin.check_camera_sizes({"rgb_static": (96, 96), "rgb_gripper": (84, 84)}, cams)
    msg = str(err.value)
    assert "\n" not in msg and "rgb_static 96x96 (policy) vs 200x200 (CALVIN split)" in msg and "rgb_gripper" not in msg
    with pytest.raises(ValueError, match="rgb_gripper 84x96"):
        calvin.check_camera_sizes({"rgb_gripper": (84, 96)}, cams)
    # the sizes an EvalConfig gives for the cameras a run uses (what a checkpoint's own sizes can replace)
    cfg = EvalConfig(env="calvin", policy="noop", calvin_dataset=str(split), static_size=(96, 96))
    assert calvin.policy_camera_sizes(cfg, ("rgb_static",)) == {"rgb_static": (96, 96)}


def test_policy_cameras_come_from_the_checkpoint(tmp_path, split):
    from robobert.policy.testing import micro_config

    ckpt = tmp_path / "ckpt"
    micro_config(cameras=("rgb_gripper",)).save(ckpt / "config.json")
    cfg = EvalConfig(env="calvin", policy="checkpoint", checkpoint=str(ckpt), calvin_dataset=str(split))
    assert calvin.policy_cameras(cfg) == ("rgb_gripper",)
    assert calvin.policy_cameras(cfg.replace(video_chains=1)) == ("rgb_gripper", "rgb_static")  # videos show the static one
    assert calvin.policy_cameras(cfg.replace(policy="noop", checkpoint=None)) == calvin.DEFAULT_CAMERAS


def test_results_are_titled_by_the_split(split, tmp_path):
    assert calvin.split_name(split) == "task_ABC_D/validation"
    assert calvin.split_name(tmp_path / "my_split") == "my_split"
    cfg = EvalConfig(env="calvin", policy="noop", calvin_dataset=str(split), chains=1)
    assert report_title(cfg) == "calvin task_ABC_D/validation (noop)"
    assert report_title(EvalConfig(policy="noop", scene="B")) == "playtable B (noop)"
    # through the runner, with a symbolic environment standing in for calvin_env
    from test_evaluate_loop import CountingEnv

    from robobert.evaluate.policies import NoopPolicy
    from robobert.evaluate.sequences import EvalChain

    chain = EvalChain(0, {"led": 0}, ("turn_on_led",))
    evaluate(cfg.replace(max_steps=2), tmp_path / "out", env_factory=lambda c: CountingEnv(),
             policy_factory=lambda c, e: NoopPolicy(), chains=[chain], progress=False)
    assert (tmp_path / "out" / "results.md").read_text().startswith("### calvin task_ABC_D/validation (noop)\n")


# --- without calvin_env ---------------------------------------------------------------------------------


def _calvin_env_missing() -> bool:
    try:
        import calvin_env  # noqa: F401
    except ImportError:
        return True
    return False


@pytest.mark.skipif(not _calvin_env_missing(), reason="calvin_env is installed here")
def test_missing_calvin_env_names_the_install_commands(split, tmp_path):
    with pytest.raises(MissingDependency) as err:
        calvin.CalvinEvalEnv(split)
    msg = str(err.value)
    assert msg.startswith("calvin_env is not installed (ModuleNotFoundError")
    for part in ("robobert[calvin]", "git clone https://github.com/mees/calvin_env.git",
                 f"checkout {calvin.CALVIN_ENV_COMMIT[:7]}", "pip install --no-deps -e calvin_env",
                 "pip install --no-deps -e calvin/calvin_models"):
        assert part in msg, part
    assert "tacto" in msg and "pip install -e calvin_env/tacto" not in msg
    cfg = EvalConfig(env="calvin", policy="noop", calvin_dataset=str(split), chains=1)
    with pytest.raises(MissingDependency, match="calvin_env is not installed"):
        calvin.check_setup(cfg, announce=False)
    with pytest.raises(MissingDependency, match="calvin_env is not installed"):
        evaluate(cfg, tmp_path / "out", progress=False)
    from robobert.cli import main

    assert main(["eval", "--env", "calvin", "--policy", "noop", "--calvin-dataset", str(split),
                 "--out", str(tmp_path / "cli"), "--no-progress"]) == 2


@pytest.mark.skipif(not _calvin_env_missing(), reason="calvin_env is installed here")
def test_a_calvin_env_folder_on_the_path_is_not_taken_for_the_package(tmp_path, monkeypatch):
    (tmp_path / "calvin_env").mkdir()  # what a checkout in the current folder looks like to `import`
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    monkeypatch.delitem(sys.modules, "calvin_env", raising=False)
    try:
        with pytest.raises(MissingDependency, match=r"found the folder .*calvin_env, not the installed package"):
            calvin.require_calvin_env()
    finally:
        sys.modules.pop("calvin_env", None)
