"""``dawam-pipeline label --candidates``: per-scene candidate sets labelled in the vocabulary label layout.

Small synthetic shards (two logs, four scenes each); the comparison is always with the vocabulary path labelling the
same trajectories, so the two code paths cannot drift apart.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dawam_core.io import sha256_file
from pipeline.cli import main as pipe_main
from pipeline.formats.labels import LabelFormatError, LabelTable
from pipeline.formats.shard import list_shards
from pipeline.pdm import LabelCol
from pipeline.stages import label as label_mod
from pipeline.stages.label import LabelStageConfig, load_trajectories, run_label, run_label_candidates
from tests.conftest import make_straight_log, write_shard_dir


def _set(dy: float = 0.0) -> np.ndarray:
    """12 straight candidates (4 speeds × 3 lateral offsets, shifted by ``dy``), float32 like the bank's."""
    t = 0.5 * np.arange(1, 9)
    return np.stack([np.stack([v * t, np.full(8, y + dy), np.zeros(8)], -1) for v in (0.0, 4.0, 8.0, 12.0)
                     for y in (0.0, 3.5, 7.0)]).astype(np.float32)


A, B = _set(), _set(0.5)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    """Shards (logs a, b) + the two sets as vocabularies + their vocabulary labels (the reference)."""
    root = tmp_path_factory.mktemp("cand")
    write_shard_dir(root / "shards", [make_straight_log(log_id="a"), make_straight_log(log_id="b", speed_mps=4.0)])
    np.save(root / "A.npy", A)
    np.save(root / "B.npy", B)
    for name in ("A", "B"):
        run_label(root / "shards", root / f"{name}.npy", root / f"vocab_{name}", LabelStageConfig())
    return root


def _ids(data: Path) -> tuple[list[str], list[str]]:
    a, b = list_shards(data / "shards")
    return list(a.scene_ids), list(b.scene_ids)


def _cands(data: Path, path: Path) -> dict[str, np.ndarray]:
    """All of log a's scenes get set A, the first scene of log b gets set B, one key matches nothing."""
    a, b = _ids(data)
    sets = {sid: A for sid in a} | {b[0]: B, "not_a_scene": A}
    np.savez(path, **sets)
    return sets


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()
            and p.name != ".dawam.lock"}


def _err_line(capsys) -> str:
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def test_candidate_labels_equal_the_vocabulary_path(data, tmp_path, capsys):
    npz = tmp_path / "c.npz"
    sets = _cands(data, npz)
    out = tmp_path / "labels"
    assert pipe_main(["label", str(data / "shards"), "--candidates", str(npz), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"1 of 6 keys of {npz} match no scene" in err and "'not_a_scene'" in err
    man = json.loads((out / "manifest.json").read_text())
    assert man["candidates_kind"] == "per_scene" and man["vocab"] == str(npz)
    assert man["vocab_sha256"] == sha256_file(npz) and man["vocab_shape"] == [12, 8, 3]
    assert man["inputs"][str(npz)] == sha256_file(npz)
    c = man["counts"]
    assert (c["scenes"], c["scenes_without_candidates"], c["candidate_keys"], c["candidate_keys_unmatched"],
            c["shards_labelled"], c["shards_without_candidates"], c["labels"]) == (5, 3, 6, 1, 2, 0, 5 * 13)
    assert man["candidate_keys_unmatched_first"] == ["not_a_scene"]
    assert [e["scenes_skipped"] for e in man["shards"]] == [0, 3]

    table = LabelTable(out, candidates_sha256=sha256_file(npz))
    ref = {"A": LabelTable(data / "vocab_A"), "B": LabelTable(data / "vocab_B")}
    a, b = _ids(data)
    assert table.kind == "per_scene" and len(table) == 5 and table.num_candidates == 12
    for sid in a + b[:1]:
        which = "B" if sid == b[0] else "A"
        np.testing.assert_array_equal(table.candidate_labels(sid), ref[which].vocab_labels(sid))
        np.testing.assert_array_equal(table.expert_labels(sid), ref[which].expert_labels(sid))
        np.testing.assert_array_equal(table.candidates(sid), sets[sid])
    for sid in b[1:]:
        assert sid not in table
        with pytest.raises(KeyError, match="with a candidate set for it"):
            table.candidate_labels(sid)
    # log a's scenes all got set A: its label files are byte for byte the vocabulary run's
    for suffix in ("vocab", "expert"):
        rel = f"labels/train/a.{suffix}.npy"
        assert (out / rel).read_bytes() == (data / "vocab_A" / rel).read_bytes()
    # the labels make sense: 7 m to the left leaves the road
    assert np.all(table.candidate_labels(a[0])[5::3, LabelCol.DAC] == 0)


def test_label_tables_say_what_they_label(data, tmp_path):
    npz = tmp_path / "c.npz"
    _cands(data, npz)
    out = tmp_path / "labels"
    run_label_candidates(data / "shards", npz, out, LabelStageConfig())
    sid = _ids(data)[0][0]
    # vocabulary consumers (the trainer, dawam eval pass their vocabulary's sha256) are refused with the reason
    with pytest.raises(LabelFormatError, match=r"labels of per-scene candidate sets .*needs vocabulary labels"):
        LabelTable(out, vocab_sha256=sha256_file(data / "A.npy"))
    table = LabelTable(out)
    with pytest.raises(LabelFormatError, match="per-scene candidate sets"):
        table.vocab_labels(sid)
    with pytest.raises(LabelFormatError, match="not the given one"):
        LabelTable(out, candidates_sha256="0" * 64)
    vocab = LabelTable(data / "vocab_A", vocab_sha256=sha256_file(data / "A.npy"))
    assert vocab.kind == "vocabulary"
    with pytest.raises(LabelFormatError, match="not of per-scene candidate sets"):
        LabelTable(data / "vocab_A", candidates_sha256=sha256_file(npz))
    with pytest.raises(LabelFormatError, match="vocabulary's entries"):
        vocab.candidates(sid)
    # the stored candidates are checked on open like the labels
    cand_file = out / "labels" / "train" / "a.candidates.npy"
    np.save(cand_file, np.load(cand_file)[:, :5])
    with pytest.raises(LabelFormatError, match=r"a\.candidates\.npy: float32 \(4, 5, 8, 3\), expected float32 "
                                               r"\(4, 12, 8, 3\)"):
        LabelTable(out)
    # a tampered kind is named
    man = json.loads((out / "manifest.json").read_text())
    man["candidates_kind"] = "mine"
    (out / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(LabelFormatError, match="'candidates_kind' is 'mine'"):
        LabelTable(out)


def test_rerun_skips_and_a_changed_set_redoes_its_shard(data, tmp_path, capsys):
    npz = tmp_path / "c.npz"
    sets = _cands(data, npz)
    out = tmp_path / "labels"
    run_label_candidates(data / "shards", npz, out, LabelStageConfig())
    before = _files(out)
    capsys.readouterr()
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*.npy")}
    run_label_candidates(data / "shards", npz, out, LabelStageConfig())
    assert "(2 already done, 0 rejected)" in capsys.readouterr().err
    assert _files(out) == before and {p: p.stat().st_mtime_ns for p in out.rglob("*.npy")} == stamps
    # a key no scene has changes nothing that is labelled: nothing redone
    np.savez(npz, **sets | {"another_stranger": B})
    run_label_candidates(data / "shards", npz, out, LabelStageConfig())
    assert "(2 already done" in capsys.readouterr().err
    # the set of log b's scene changed: that shard is redone, log a's is not
    b0 = _ids(data)[1][0]
    np.savez(npz, **sets | {b0: A})
    man = run_label_candidates(data / "shards", npz, out, LabelStageConfig())
    assert "(1 already done" in capsys.readouterr().err
    assert man["vocab_sha256"] == sha256_file(npz)
    np.testing.assert_array_equal(LabelTable(out).candidate_labels(b0), LabelTable(data / "vocab_A").vocab_labels(b0))
    # so does another mode, and a deleted label file is rewritten
    (out / "labels" / "train" / "a.vocab.npy").unlink()
    run_label_candidates(data / "shards", npz, out, LabelStageConfig())
    assert "(1 already done" in capsys.readouterr().err
    run_label_candidates(data / "shards", npz, out, LabelStageConfig(mode="v2"))
    assert "(0 already done" in capsys.readouterr().err


def test_interrupted_run_resumes_to_identical_bytes(data, tmp_path, monkeypatch, capsys):
    npz = tmp_path / "c.npz"
    _cands(data, npz)
    clean = tmp_path / "clean"
    run_label_candidates(data / "shards", npz, clean, LabelStageConfig())
    real = label_mod._label_candidates_one
    calls = []

    def interrupted(p, out):
        calls.append(p.shard.log_id)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(p, out)

    monkeypatch.setattr(label_mod, "_label_candidates_one", interrupted)
    killed = tmp_path / "killed"
    with pytest.raises(KeyboardInterrupt):
        run_label_candidates(data / "shards", npz, killed, LabelStageConfig())
    assert not (killed / "manifest.json").exists() and (killed / "labels" / "train" / "a.done.json").exists()
    monkeypatch.setattr(label_mod, "_label_candidates_one", real)
    capsys.readouterr()
    run_label_candidates(data / "shards", npz, killed, LabelStageConfig())
    assert "(1 already done" in capsys.readouterr().err
    assert _files(killed) == _files(clean)


def test_process_workers_give_identical_bytes(data, tmp_path):
    npz = tmp_path / "c.npz"
    _cands(data, npz)
    run_label_candidates(data / "shards", npz, tmp_path / "serial", LabelStageConfig())
    run_label_candidates(data / "shards", npz, tmp_path / "pool", LabelStageConfig(workers=2, backend="process"))
    assert _files(tmp_path / "serial") == _files(tmp_path / "pool")


def test_shards_and_splits_without_keys(data, tmp_path, capsys):
    a, b = _ids(data)
    npz = tmp_path / "c.npz"
    np.savez(npz, **{a[1]: A})
    man = run_label_candidates(data / "shards", npz, tmp_path / "l", LabelStageConfig())
    c = man["counts"]
    assert (c["shards"], c["shards_labelled"], c["shards_without_candidates"], c["scenes"],
            c["scenes_without_candidates"], c["candidate_keys_unmatched"]) == (2, 1, 1, 1, 7, 0)
    assert [e["scene_ids"] for e in man["shards"]] == [[a[1]]]
    assert "7 scenes without a set skipped" in capsys.readouterr().err
    # a split that holds none of the keys is an empty match
    shards = tmp_path / "shards"
    write_shard_dir(shards, [make_straight_log(log_id="a"), make_straight_log(log_id="b", speed_mps=4.0)],
                    splits={"b": "val"})
    assert pipe_main(["label", str(shards), "--candidates", str(npz), "--out", str(tmp_path / "v"),
                      "--split", "val"]) == 2
    assert f"{npz}: none of its 1 keys is a scene id of the shards of {shards} (split 'val')" in _err_line(capsys)


def _write(path: Path, **arrays) -> Path:
    np.savez(path, **arrays)
    return path


def test_bad_candidate_files_are_one_line_and_write_nothing(data, tmp_path, capsys):
    a, b = _ids(data)
    d = tmp_path
    obj = np.empty(2, dtype=object)
    obj[0], obj[1] = A, A
    cases = {
        "shape": (_write(d / "shape.npz", **{a[0]: A, a[1]: A[:, :7]}), f"key '{a[1]}': expected K×8×3 poses"),
        "nan": (_write(d / "nan.npz", **{a[0]: np.where(np.arange(3) == 1, np.nan, A)}),
                f"key '{a[0]}': poses contain NaN/inf"),
        "int": (_write(d / "int.npz", **{a[0]: A.astype(np.int32)}), f"key '{a[0]}': expected float poses"),
        "far": (_write(d / "far.npz", **{a[0]: A * 1e5}), f"key '{a[0]}': poses reach"),
        "degrees": (_write(d / "deg.npz", **{a[0]: A + np.array([0, 0, 90.0], np.float32)}),
                    f"key '{a[0]}': headings reach 90 (expected radians"),
        "K": (_write(d / "k.npz", **{a[0]: A, b[0]: A[:3]}),
              f"key '{b[0]}' has 3 candidates, the first key has 12: every scene needs the same K"),
        "pickle": (_write(d / "pickle.npz", **{a[0]: A, a[1]: obj}),
                   f"key '{a[1]}' is an object array (pickled data is refused)"),
        "empty match": (_write(d / "none.npz", nobody=A, nobody_else=A),
                        "none of its 2 keys is a scene id of the shards of"),
        "no arrays": (_write(d / "empty.npz"), "holds no arrays"),
    }
    np.save(d / "single.npy", A)
    cases["npy"] = (d / "single.npy", "is a single .npy array, expected an .npz of per-scene candidate sets")
    (d / "junk.npz").write_bytes(b"not a zip file at all")
    cases["junk"] = (d / "junk.npz", "not an .npz archive (no zip header)")
    (d / "trunc.npz").write_bytes((d / "shape.npz").read_bytes()[:200])
    cases["truncated"] = (d / "trunc.npz", "trunc.npz:")
    cases["missing"] = (d / "missing.npz", "missing.npz: no such candidate file")
    cases["dir"] = (d, "is a directory; pass an .npz")
    for name, (path, want) in cases.items():
        out = d / f"out_{name.replace(' ', '_')}"
        rc = pipe_main(["label", str(data / "shards"), "--candidates", str(path), "--out", str(out)])
        line = _err_line(capsys)
        assert rc == 2, name
        assert want in line and str(path) in line, (name, line)
        assert not out.exists(), name


def test_exactly_one_trajectory_source(data, tmp_path, capsys):
    args = ["label", str(data / "shards"), "--out", str(tmp_path / "l")]
    for extra in ([], ["--vocab", str(data / "A.npy"), "--candidates", str(tmp_path / "c.npz")]):
        with pytest.raises(SystemExit) as e:
            pipe_main(args + extra)
        assert e.value.code == 2
    assert "one of the arguments --vocab --candidates is required" in capsys.readouterr().err
    # an .npz handed to --vocab says where it belongs
    npz = _write(tmp_path / "c.npz", x=A)
    with pytest.raises(ValueError, match="per-scene candidate sets go to `label --candidates`"):
        load_trajectories(npz)


def test_ego_choice_applies_to_candidate_sets(data, tmp_path):
    npz = tmp_path / "c.npz"
    _cands(data, npz)
    out = tmp_path / "l"
    man = run_label_candidates(data / "shards", npz, out, LabelStageConfig(ego="pacifica"))
    assert man["config"]["ego"] == "pacifica" and all(e["ego"] == "pacifica" for e in man["shards"])


@pytest.mark.slow
def test_kill_9_at_random_moments_then_resume_gives_identical_bytes(tmp_path):
    from tests.test_integrity import _kill_and_resume

    write_shard_dir(tmp_path / "shards", [make_straight_log(duration_s=16.0, log_id=n, speed_mps=v)
                                          for n, v in (("a", 8.0), ("b", 4.0), ("c", 6.0))])
    rng = np.random.default_rng(7)
    ids = [sid for s in list_shards(tmp_path / "shards") for sid in s.scene_ids]
    big = np.concatenate([_set(dy) for dy in np.linspace(-1.0, 1.0, 20)])  # K = 240
    np.savez(tmp_path / "c.npz", **{sid: big[rng.permutation(len(big))] for sid in ids})

    def args(out: Path) -> list[str]:
        return ["label", str(tmp_path / "shards"), "--candidates", str(tmp_path / "c.npz"), "--out", str(out),
                "--workers", "2"]

    assert pipe_main(args(tmp_path / "clean")) == 0
    _kill_and_resume(args(tmp_path / "killed"), rng.uniform(2.5, 4.5, size=2).tolist())
    assert _files(tmp_path / "killed") == _files(tmp_path / "clean")
