"""The restricted unpickler for OpenScene logs: nothing but numpy arrays and builtin containers comes back."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from pipeline.sources.navsim.pickles import ALLOWED_GLOBALS, PickleLoadError, load_pickle, loads_restricted
from tests.conftest import shared_data

LOG_NAME = "2021.01.11.14.03.27_veh-41_01017_01240"


class _RunsCode:
    """Unpickling this calls os.system (what a malicious log would do)."""

    def __init__(self, cmd: str):
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


def test_code_execution_is_refused_and_never_runs(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    for proto in (2, 4, 5):
        data = pickle.dumps([{"token": "x", "evil": _RunsCode(f"touch {marker}")}], protocol=proto)
        with pytest.raises(PickleLoadError, match=r"forbidden global (posix|os|nt)\.system") as e:
            loads_restricted(data, "evil.pkl")
        assert "\n" not in str(e.value) and str(e.value).startswith("evil.pkl: refused")
        assert not marker.exists()


@pytest.mark.parametrize("module, name", [("builtins", "eval"), ("builtins", "getattr"), ("subprocess", "Popen"),
                                          ("numpy", "load"), ("numpy.lib.npyio", "load"), ("pickle", "loads")])
def test_other_globals_are_refused_by_name(module: str, name: str) -> None:
    data = b"\x80\x04\x95\x00\x00\x00\x00\x00\x00\x00\x00\x8c" + bytes([len(module)]) + module.encode() + \
        b"\x8c" + bytes([len(name)]) + name.encode() + b"\x93."
    with pytest.raises(PickleLoadError, match=rf"forbidden global {module}\.{name}"):
        loads_restricted(data)
    assert (module, name) not in ALLOWED_GLOBALS


def test_codecs_encode_only_latin1() -> None:
    ok = pickle.dumps(np.arange(4, dtype=np.float32), protocol=2)  # uses _codecs.encode(..., 'latin1')
    np.testing.assert_array_equal(loads_restricted(ok), np.arange(4, dtype=np.float32))
    bad = ok.replace(b"latin1", b"rot_13")
    with pytest.raises(PickleLoadError, match="forbidden call _codecs.encode"):
        loads_restricted(bad)


@pytest.mark.parametrize("proto", [2, 3, 4, 5])
def test_numpy_arrays_and_containers_round_trip(proto: int) -> None:
    obj = [{"a": np.arange(6, dtype=np.int64).reshape(2, 3), "b": np.float64(1.5), "c": {1, 2}, "d": (None, True),
            "e": np.eye(3)[:, ::-1], "f": np.array(["x", "yy"]), "g": np.zeros((0, 7)), "h": [np.int64(3)]}]
    back = loads_restricted(pickle.dumps(obj, protocol=proto))
    for k in ("a", "e", "f", "g"):
        np.testing.assert_array_equal(back[0][k], obj[0][k])
        assert back[0][k].dtype == obj[0][k].dtype
    assert back[0]["b"] == 1.5 and back[0]["c"] == {1, 2} and back[0]["d"] == (None, True)


def test_truncated_pickle_names_the_file(tmp_path: Path) -> None:
    src = shared_data("navsim_fixture") / "navsim_logs" / "navfix1" / f"{LOG_NAME}.pkl"
    bad = tmp_path / "short.pkl"
    bad.write_bytes(src.read_bytes()[:5000])
    with pytest.raises(PickleLoadError, match=r"short\.pkl: truncated pickle") as e:
        load_pickle(bad)
    assert "\n" not in str(e.value)
    with pytest.raises(PickleLoadError, match=r"nothing\.pkl: cannot read"):
        load_pickle(tmp_path / "nothing.pkl")
    (tmp_path / "junk.pkl").write_bytes(b"not a pickle at all")
    with pytest.raises(PickleLoadError, match=r"junk\.pkl: (corrupt|truncated) pickle"):
        load_pickle(tmp_path / "junk.pkl")


def test_fixture_log_loads() -> None:
    path = shared_data("navsim_fixture") / "navsim_logs" / "navfix1" / f"{LOG_NAME}.pkl"
    frames = load_pickle(path)
    assert isinstance(frames, list) and len(frames) == 40
    f = frames[5]
    assert f["token"] == "b3ecdd54fa1393d8" and f["log_name"] == LOG_NAME
    assert isinstance(f["ego2global_rotation"], np.ndarray) and f["ego2global_rotation"].shape == (4,)
    assert f["anns"]["gt_boxes"].shape == (len(f["anns"]["gt_names"]), 7)
    assert f["cams"]["CAM_F0"]["cam_intrinsic"].shape == (3, 3)


@pytest.mark.parametrize("module", ["numpy.core.multiarray", "numpy._core.multiarray"])
def test_both_spellings_of_reconstruct(module: str) -> None:
    """Older numpy (real OpenScene files) writes numpy.core.multiarray._reconstruct, numpy >= 2 numpy._core."""
    data = pickle.dumps(np.arange(3.0), protocol=2).replace(b"cnumpy._core.multiarray\n", f"c{module}\n".encode())
    np.testing.assert_array_equal(loads_restricted(data), np.arange(3.0))
