"""Bounded fuzzing of the readers of what the pipeline reads from disk: MCAP logs, scene shards and their indexes.

Five artefact kinds, each mutated from one small valid original with a fixed seed and read back through every
reader that takes it:

* ``log``: bytes of a 2 s MCAP log (:func:`pipeline.log.write_log` of :func:`tests.conftest.make_straight_log`),
  read with :func:`pipeline.log.read_log`;
* ``shard``: bytes of a two-scene shard tar (:func:`pipeline.formats.shard.write_shard` of
  :func:`pipeline.scenes.cut_scenes`), read with ``load_index``, ``iter_shard`` (with and without the manifest's
  scene ids) and ``SceneDataset`` (``ds[i]``, ``observation``, ``targets``);
* ``index``: the shard's ``.idx.npy``: entries set to negative, huge, overlapping or shifted values, rows dropped,
  duplicated or swapped, wrong dtype, shape, byte order or memory order, other file formats, and byte mutations;
* ``log-payload``: one message's bytes, a log time, a metadata value or a channel's encoding changed and the file
  rewritten **with valid CRCs** (what a buggy producer writes), so the decoders and validators see it;
* ``shard-payload``: npz arrays, json fields, JPEG members or member names made invalid by the format (wrong
  dtype, shape, NaN, 1e300, bad offsets, unknown values, inconsistent ids) and rewritten with valid CRCs/headers.

Byte mutations: bit flips, byte overwrites, truncation at a random offset, insertion and deletion of byte runs;
half of them land in structural regions (MCAP header, chunk and metadata records, summary, footer; tar headers,
padding and the end of archive; the ``.npy`` header).

The contract checked: no exception other than ``LogValidationError`` / ``ShardError`` (``ArtifactError``); a read
that succeeds returns exactly the original content (``log``, ``shard``, ``index``: every reader; ``shard-payload``:
every mutation is rejected); for ``log-payload`` a log that reads may differ from the original (its bytes are valid,
the producer wrote different values) but must pass :func:`pipeline.log.validate.check_log`: the reader never
returns what the writer would refuse. ``benchmarks/fuzz.py`` runs the same with 20,000 mutations per kind.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import random
import shutil
import struct
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dawam_core.io import ArtifactError, npz_bytes
from pipeline.formats import shard as shard_mod
from pipeline.formats.shard import (
    M_CAM0,
    M_FUTURE,
    M_JSON,
    M_NPZ,
    MEMBERS,
    SceneDataset,
    ShardReader,
    index_path,
    iter_shard,
    load_index,
    write_shard_dir,
)
from pipeline.log import LogValidationError, read_log, write_log
from pipeline.log.validate import check_log
from pipeline.scenes import SceneConfig, cut_scenes
from pipeline.types import LogSegment, Observation, Scene
from tests.conftest import make_straight_log

ALLOWED = (LogValidationError, ArtifactError)  # ShardError is an ArtifactError
KINDS = ("log", "shard", "index", "log-payload", "shard-payload")
SEED = 20240601


@dataclasses.dataclass
class Counts:
    """Outcomes of one kind. ``different`` (a successful read returning other content) and ``unhandled`` must be
    0; ``invalid`` (log-payload: a log returned that the writer would refuse) must be 0."""

    kind: str
    mutations: int = 0
    rejected: int = 0
    identical: int = 0
    different: int = 0
    valid_different: int = 0  # log-payload only: accepted, different, and passing check_log (a legitimate log)
    invalid: int = 0
    unhandled: int = 0
    seconds: float = 0.0
    examples: list[str] = dataclasses.field(default_factory=list)

    def note(self, what: str) -> None:
        if len(self.examples) < 10:
            self.examples.append(what)

    @property
    def per_second(self) -> float:
        return self.mutations / self.seconds if self.seconds else 0.0

    def line(self) -> str:
        extra = f", accepted valid-different {self.valid_different}" if self.kind == "log-payload" else ""
        return (f"{self.kind:13s} mutations {self.mutations:6d}: rejected {self.rejected}, accepted identical "
                f"{self.identical}, accepted different {self.different}{extra}, invalid accepted {self.invalid}, "
                f"unhandled {self.unhandled}; {self.seconds:.1f} s, {self.per_second:.0f} mutations/s")


# ------------------------------------------------------------------------------------------------ byte mutations


def mutate_bytes(data: bytes, rng: random.Random, hot: Sequence[tuple[int, int]] = ()) -> tuple[bytes, str]:
    """One random mutation of ``data`` (always different bytes); half of the offsets fall in ``hot`` regions."""
    n = len(data)

    def pos() -> int:
        if hot and rng.random() < 0.5:
            a, b = rng.choice(hot)
            a, b = min(a, n - 1), min(max(b, a + 1), n)
            return rng.randrange(a, max(a + 1, b))
        return rng.randrange(n)

    op = rng.choice(("flip", "flip", "overwrite", "truncate", "insert", "delete"))
    buf = bytearray(data)
    if op == "flip":
        bits = sorted({pos() * 8 + rng.randrange(8) for _ in range(rng.choice((1, 1, 2, 3)))})
        for b in bits:
            buf[b // 8] ^= 1 << (b % 8)
        return bytes(buf), f"flip bits {bits}"
    if op == "overwrite":
        at = pos()
        run = bytes(rng.randrange(256) for _ in range(rng.choice((1, 1, 2, 4, 8, 16))))
        run = run[:n - at]
        if run[0] == buf[at]:
            run = bytes([run[0] ^ 0xFF]) + run[1:]
        buf[at:at + len(run)] = run
        return bytes(buf), f"overwrite {len(run)} bytes at {at}"
    if op == "truncate":
        at = pos()
        return data[:at], f"truncate at {at}"
    if op == "insert":
        at = rng.randrange(n + 1) if rng.random() < 0.5 else pos()
        run = bytes(rng.randrange(256) for _ in range(rng.choice((1, 2, 4, 16, 64))))
        return data[:at] + run + data[at:], f"insert {len(run)} bytes at {at}"
    at = pos()
    k = min(rng.choice((1, 2, 4, 16, 64)), n - at)
    return data[:at] + data[at + k:], f"delete {k} bytes at {at}"


# ------------------------------------------------------------------------------------------------ comparisons


def _arr_eq(a: Any, b: Any) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))


def observations_equal(a: Observation, b: Observation) -> bool:
    return (a.scene_id, a.log_id, a.t0_ns, a.camera_jpegs, a.driving_command) == \
        (b.scene_id, b.log_id, b.t0_ns, b.camera_jpegs, b.driving_command) and \
        _arr_eq(a.ego_history, b.ego_history) and _arr_eq(a.ego_status, b.ego_status)


def scenes_equal(a: Scene, b: Scene) -> bool:
    return observations_equal(a.obs, b.obs) and a.future_jpeg == b.future_jpeg and a.ego_spec == b.ego_spec \
        and a.split == b.split and all(_arr_eq(getattr(a, k), getattr(b, k)) for k in (
            "expert_future", "expert_future_10hz", "world_from_scene", "lane_center_xy", "lane_center_offsets",
            "lane_center_id")) and all(_arr_eq(getattr(a.world, k), getattr(b.world, k)) for k in a.world.KEYS)


def logs_identical(a: LogSegment, b: LogSegment) -> bool:
    """Every field :func:`read_log` returns, exactly (yaw and extrinsic too, not within a tolerance)."""
    from tests.test_logio import assert_logs_equal

    try:
        assert_logs_equal(a, b)
    except AssertionError:
        return False
    exact = _arr_eq(a.ego_yaw_rad, b.ego_yaw_rad) and a.agents.state.shape == b.agents.state.shape and \
        bool(np.array_equal(a.agents.state, b.agents.state, equal_nan=True))  # NaN = unknown velocity
    cams = (a.camera is None and b.camera is None) or (
        a.camera is not None and b.camera is not None and _arr_eq(a.camera.ego_from_cam, b.camera.ego_from_cam))
    return bool(exact and cams)


# ------------------------------------------------------------------------------------------------ artefacts


def _mcap_hot_regions(raw: bytes) -> list[tuple[int, int]]:
    """Byte ranges of the MCAP structure: header, chunk record headers, message indexes, metadata, DataEnd,
    summary and footer."""
    from mcap.reader import make_reader

    summary = make_reader(io.BytesIO(raw)).get_summary()
    regions = [(0, 64)]
    for ci in summary.chunk_indexes:
        regions.append((ci.chunk_start_offset, ci.chunk_start_offset + 64))
        end = ci.chunk_start_offset + ci.chunk_length
        regions.append((end, end + ci.message_index_length))
    for mi in summary.metadata_indexes:
        regions.append((mi.offset, mi.offset + mi.length))
    summary_start = struct.unpack_from("<Q", raw, len(raw) - 8 - 29 + 9)[0]
    regions += [(summary_start - 13, summary_start), (summary_start, len(raw) - 37), (len(raw) - 37, len(raw))]
    return regions


@dataclasses.dataclass
class LogArtifact:
    path: Path
    raw: bytes
    ref: LogSegment
    hot: list[tuple[int, int]]


def make_log_artifact(work: Path) -> LogArtifact:
    work.mkdir(parents=True, exist_ok=True)
    path = work / "orig.mcap"
    write_log(make_straight_log(duration_s=2.0), path)
    raw = path.read_bytes()
    return LogArtifact(path, raw, read_log(path), _mcap_hot_regions(raw))


@dataclasses.dataclass
class ShardArtifact:
    root: Path  # a shard directory (manifest + one shard), the copy the readers read
    tar: Path
    tar_raw: bytes
    idx_raw: bytes
    index: np.ndarray
    scene_ids: tuple[str, ...]
    scenes: list[Scene]  # as read back from the original
    observations: list[Observation]
    rows: list[tuple[str, list[bytes]]]  # (key, payloads) of the original
    hot: list[tuple[int, int]]


def make_shard_artifact(work: Path) -> ShardArtifact:
    log = make_straight_log(duration_s=7.0)
    scenes, _ = cut_scenes(log, SceneConfig(max_agents=8))
    assert len(scenes) == 2
    root = write_shard_dir(work / "shards", [("train", log.log_id, scenes)])
    tar = root / "shards" / "train" / f"{log.log_id}.tar"
    index = load_index(tar)
    back = list(iter_shard(tar))
    ds = SceneDataset(root)
    reader = ShardReader(tar)
    rows = [reader.read(r) for r in range(len(reader))]
    reader.close()
    hot = [(int(o) - 512, int(o)) for o in index[..., 0].ravel()]  # tar headers
    hot += [(int(o + s), int(o + s) + 512) for o, s in index[..., :2].reshape(-1, 2)]  # padding after data
    end = shard_mod._padded(int(index[-1, -1, 0] + index[-1, -1, 1]))
    hot.append((end, tar.stat().st_size))  # end of archive
    return ShardArtifact(root, tar, tar.read_bytes(), index_path(tar).read_bytes(), index,
                         tuple(s.obs.scene_id for s in back), back,
                         [ds.observation(i) for i in range(len(ds))], rows, hot)


# ------------------------------------------------------------------------------------------------ readers


def _classify(counts: Counts, desc: str, outcomes: list[tuple[str, str]]) -> None:
    """Fold the per-reader outcomes of one mutation into ``counts``."""
    counts.mutations += 1
    kinds = {o for o, _ in outcomes}
    for o, what in outcomes:
        if o in ("unhandled", "different", "invalid"):
            counts.note(f"{desc}: {what}")
    if "unhandled" in kinds:
        counts.unhandled += 1
    elif "different" in kinds:
        counts.different += 1
    elif "invalid" in kinds:
        counts.invalid += 1
    elif "rejected" in kinds:
        counts.rejected += 1
    elif "valid_different" in kinds:
        counts.valid_different += 1
    else:
        counts.identical += 1


def _attempt(name: str, fn: Callable[[], bool]) -> tuple[str, str]:
    """Run one reader; ``fn`` returns whether what it read equals the original."""
    try:
        same = fn()
    except ALLOWED as e:
        if "\n" in str(e) and not isinstance(e, LogValidationError):
            return "unhandled", f"{name}: multi-line {type(e).__name__}: {e!r}"
        return "rejected", ""
    except Exception as e:  # noqa: BLE001 - what the fuzzer is looking for
        return "unhandled", f"{name}: {type(e).__name__}: {e}"
    return ("identical", "") if same else ("different", f"{name} returned different content")


def read_shard_everywhere(art: ShardArtifact) -> list[tuple[str, str]]:
    """Every shard reader over the (mutated) files in ``art.root``."""
    n = len(art.scenes)

    def index_only() -> bool:
        load_index(art.tar)
        return True  # the index itself is not content: what the readers below return is checked

    def plain() -> bool:
        got = list(iter_shard(art.tar))
        return len(got) == n and all(scenes_equal(a, b) for a, b in zip(art.scenes, got))

    def with_ids() -> bool:
        got = list(iter_shard(art.tar, n, art.scene_ids))
        return len(got) == n and all(scenes_equal(a, b) for a, b in zip(art.scenes, got))

    def dataset() -> bool:
        ds = SceneDataset(art.root)
        try:
            if len(ds) != n:
                return False
            ok = True
            for i in range(n):
                ok &= scenes_equal(art.scenes[i], ds[i])
                ok &= observations_equal(art.observations[i], ds.observation(i))
                obs, fut, fjpeg = ds.targets(i)
                ok &= observations_equal(art.observations[i], obs) and _arr_eq(fut, art.scenes[i].expert_future) \
                    and fjpeg == art.scenes[i].future_jpeg
            return bool(ok)
        finally:
            ds.close()

    readers = (("load_index", index_only), ("iter_shard", plain), ("iter_shard(ids)", with_ids),
               ("SceneDataset", dataset))
    return [_attempt(name, fn) for name, fn in readers]


def _restore(art: ShardArtifact) -> None:
    art.tar.write_bytes(art.tar_raw)
    index_path(art.tar).write_bytes(art.idx_raw)


# ------------------------------------------------------------------------------------------------ kinds


def fuzz_log(n: int, seed: int, work: Path) -> Counts:
    art = make_log_artifact(work)
    rng = random.Random(seed)
    counts = Counts("log")
    p = work / "mutated.mcap"
    t = time.perf_counter()
    for _ in range(n):
        data, desc = mutate_bytes(art.raw, rng, art.hot)
        p.write_bytes(data)
        _classify(counts, desc, [_attempt("read_log", lambda: logs_identical(art.ref, read_log(p)))])
    counts.seconds = time.perf_counter() - t
    return counts


def fuzz_shard(n: int, seed: int, work: Path) -> Counts:
    art = make_shard_artifact(work)
    rng = random.Random(seed)
    counts = Counts("shard")
    t = time.perf_counter()
    for _ in range(n):
        data, desc = mutate_bytes(art.tar_raw, rng, art.hot)
        art.tar.write_bytes(data)
        _classify(counts, desc, read_shard_everywhere(art))
    _restore(art)
    counts.seconds = time.perf_counter() - t
    return counts


def _save_npy(path: Path, arr: np.ndarray, fortran: bool = False) -> None:
    with open(path, "wb") as f:
        if fortran:
            np.lib.format.write_array(f, np.asfortranarray(arr), allow_pickle=True)
        else:
            np.lib.format.write_array(f, arr, allow_pickle=True)


def mutate_index(art: ShardArtifact, rng: random.Random, path: Path) -> str:
    """Write one mutated index to ``path``; returns what was done."""
    idx = art.index.copy()
    size = len(art.tar_raw)
    r = rng.random()
    if r < 0.3:
        data, desc = mutate_bytes(art.idx_raw, rng, [(0, 128)])
        path.write_bytes(data)
        return desc
    if r < 0.6:
        s, m, c = rng.randrange(idx.shape[0]), rng.randrange(idx.shape[1]), rng.randrange(idx.shape[2])
        v = int(idx[s, m, c])
        other = art.index.reshape(-1, 3)[rng.randrange(idx.shape[0] * idx.shape[1]), c]
        new = rng.choice([-1, -512, -4096, 0, 1, 511, 512, 513, size, size + 512, size * 2, 2**31, 2**32, 2**60,
                          2**62, 2**63 - 1, -2**63, v + 1, v - 1, v + 512, v - 512, int(other),
                          rng.randrange(-2**63, 2**63)])
        if new == v:
            new = v + 1 if v < 2**63 - 1 else v - 1
        idx[s, m, c] = new
        _save_npy(path, idx)
        return f"entry ({s}, {m}, {c}) {v} -> {new}"
    if r < 0.75:
        op = rng.choice(("swap rows", "swap members", "drop first", "drop last", "duplicate", "append zeros",
                         "empty", "overlap"))
        if op == "swap rows":
            idx = idx[::-1].copy()
        elif op == "swap members":
            a, b = rng.sample(range(len(MEMBERS)), 2)
            idx[:, [a, b]] = idx[:, [b, a]]
        elif op == "drop first":
            idx = idx[1:]
        elif op == "drop last":
            idx = idx[:-1]
        elif op == "duplicate":
            idx = np.concatenate([idx, idx[-1:]])
        elif op == "append zeros":
            idx = np.concatenate([idx, np.zeros_like(idx[:1])])
        elif op == "empty":
            idx = idx[:0]
        else:  # a member overlapping the previous one
            flat = idx.reshape(-1, 3)
            k = rng.randrange(1, len(flat))
            flat[k, 0] = flat[k - 1, 0] + rng.choice((0, 512, int(flat[k - 1, 1]) // 2 // 512 * 512))
        _save_npy(path, idx)
        return op
    if r < 0.9:
        op = rng.choice(("int32", "uint64", "float64", ">i8", "int16", "object", "bool", "(n,5,2)", "(n,4,3)",
                         "(n*5,3)", "(n,5,3,1)", "0-d", "transposed", "fortran"))
        if op in ("int32", "uint64", "float64", ">i8", "int16", "bool"):
            _save_npy(path, idx.astype(op))
        elif op == "object":
            _save_npy(path, idx.astype(object))
        elif op == "(n,5,2)":
            _save_npy(path, idx[..., :2].copy())
        elif op == "(n,4,3)":
            _save_npy(path, idx[:, :4].copy())
        elif op == "(n*5,3)":
            _save_npy(path, idx.reshape(-1, 3))
        elif op == "(n,5,3,1)":
            _save_npy(path, idx[..., None])
        elif op == "0-d":
            _save_npy(path, np.array(7, np.int64))
        elif op == "transposed":
            _save_npy(path, idx.transpose(0, 2, 1).copy())
        else:
            _save_npy(path, idx, fortran=True)
        return f"dtype/shape {op}"
    op = rng.choice(("npz", "empty file", "text", "header only", "huge shape", "trailing bytes", "pickle"))
    if op == "npz":
        buf = io.BytesIO()
        np.savez(buf, idx=idx)
        path.write_bytes(buf.getvalue())
    elif op == "empty file":
        path.write_bytes(b"")
    elif op == "text":
        path.write_text("0 512 123\n")
    elif op == "header only":
        path.write_bytes(art.idx_raw[:128])
    elif op == "huge shape":  # a header promising 10^15 scenes over the original data
        hdr = art.idx_raw[:128].replace(f"({len(idx)}, 5, 3)".encode(), b"(1000000000000000, 5, 3)")
        hdr = hdr[:127].ljust(127) + b"\n" if len(hdr) >= 128 else hdr[:-1].ljust(127) + b"\n"
        path.write_bytes(hdr + art.idx_raw[128:])
    elif op == "trailing bytes":
        path.write_bytes(art.idx_raw + b"\0" * 8)
    else:
        import pickle

        path.write_bytes(pickle.dumps(idx))
    return f"format {op}"


def fuzz_index(n: int, seed: int, work: Path) -> Counts:
    art = make_shard_artifact(work)
    rng = random.Random(seed)
    counts = Counts("index")
    p = index_path(art.tar)
    t = time.perf_counter()
    for _ in range(n):
        desc = mutate_index(art, rng, p)
        _classify(counts, desc, read_shard_everywhere(art))
    _restore(art)
    counts.seconds = time.perf_counter() - t
    return counts


# ---- log payloads (valid CRCs)


@dataclasses.dataclass
class _Mcap:
    header: Any
    schemas: list[Any]
    channels: list[Any]
    messages: list[tuple[int, int, bytes]]  # (channel id, log_time, data)
    metadata: list[tuple[str, dict[str, str]]]


def _parse_mcap(raw: bytes) -> _Mcap:
    from mcap.reader import make_reader

    reader = make_reader(io.BytesIO(raw))
    summary = reader.get_summary()
    msgs = [(ch.id, m.log_time, m.data) for _, ch, m in reader.iter_messages(log_time_order=False)]
    meta = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
    return _Mcap(reader.get_header(), [summary.schemas[k] for k in sorted(summary.schemas)],
                 [summary.channels[k] for k in sorted(summary.channels)], msgs, meta)


def _write_mcap(m: _Mcap, channels: list[Any] | None = None) -> bytes:
    """Rewrite with the mcap writer, all CRCs on (the file is intact; only its content is what it is)."""
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter

    from pipeline.log.write import _DATA_CRC

    out = io.BytesIO()
    w = McapWriter(out, compression=CompressionType.ZSTD, **_DATA_CRC)
    w.start(profile=m.header.profile, library=m.header.library)
    sid = {s.id: w.register_schema(name=s.name, encoding=s.encoding, data=s.data) for s in m.schemas}
    cid = {c.id: w.register_channel(topic=c.topic, message_encoding=c.message_encoding,
                                    schema_id=sid.get(c.schema_id, 0), metadata=dict(c.metadata))
           for c in (channels or m.channels)}
    for ch, t, data in m.messages:
        w.add_message(cid[ch], log_time=t, data=data, publish_time=t)
    for name, md in m.metadata:
        w.add_metadata(name, md)
    w.finish()
    return out.getvalue()


def mutate_log_payload(m: _Mcap, rng: random.Random) -> tuple[bytes, str]:
    r = rng.random()
    msgs, meta, channels = list(m.messages), [(n, dict(d)) for n, d in m.metadata], None
    if r < 0.7:
        k = rng.randrange(len(msgs))
        ch, t, data = msgs[k]
        new, desc = mutate_bytes(data, rng) if data else (b"\x08\x01", "fill")
        msgs[k] = (ch, t, new)
        desc = f"message {k} (channel {ch}): {desc}"
    elif r < 0.8:
        k = rng.randrange(len(msgs))
        ch, t, data = msgs[k]
        prev = next((pt for pc, pt, _ in reversed(msgs[:k]) if pc == ch), t - 1)
        new = rng.choice([t + 1, t - 1, prev, 0, 2**63, 2**64 - 1, rng.randrange(2**64), t + 10**9])
        msgs[k] = (ch, new, data)
        desc = f"message {k} (channel {ch}): log_time {t} -> {new}"
    elif r < 0.92:
        name, md = meta[0]
        key = rng.choice(sorted(md))
        op = rng.choice(("mutate", "mutate", "delete", "add"))
        if op == "mutate":
            new, d = mutate_bytes(md[key].encode() or b"x", rng)
            md[key] = new.decode("latin-1")
        elif op == "delete":
            del md[key]
        else:
            md[f"junk{rng.randrange(100)}"] = "1"
        meta[0] = (name, md)
        desc = f"metadata {key}: {op}"
    elif r < 0.96:
        channels = list(m.channels)
        k = rng.randrange(len(channels))
        c = channels[k]
        enc = rng.choice(("json", "protobuf", "cbor", "ros1", ""))
        channels[k] = dataclasses.replace(c, message_encoding=enc)
        desc = f"channel {c.topic}: encoding {c.message_encoding} -> {enc}"
    else:
        schemas = list(m.schemas)
        k = rng.randrange(len(schemas))
        new, d = mutate_bytes(schemas[k].data, rng)
        schemas[k] = dataclasses.replace(schemas[k], data=new)
        m = dataclasses.replace(m, schemas=schemas)
        desc = f"schema {schemas[k].name}: {d}"
    data = _write_mcap(dataclasses.replace(m, messages=msgs, metadata=meta), channels)
    return data, desc


def fuzz_log_payload(n: int, seed: int, work: Path) -> Counts:
    """Alternates between the protobuf original and the same log json-encoded (the reader's other decoder)."""
    from pipeline.log.write import _write_log

    art = make_log_artifact(work)
    _write_log(make_straight_log(duration_s=2.0), work / "orig.json.mcap", message_encoding="json")
    originals = [_parse_mcap(art.raw), _parse_mcap((work / "orig.json.mcap").read_bytes())]
    assert logs_identical(art.ref, read_log(work / "orig.json.mcap"))
    rng = random.Random(seed)
    counts = Counts("log-payload")
    p = work / "payload.mcap"
    t = time.perf_counter()
    for i in range(n):
        data, desc = mutate_log_payload(originals[i % 2], rng)
        desc = f"{('protobuf', 'json')[i % 2]} {desc}"
        p.write_bytes(data)
        try:
            got = read_log(p)
        except LogValidationError:
            outcome = ("rejected", "")
        except Exception as e:  # noqa: BLE001
            outcome = ("unhandled", f"read_log: {type(e).__name__}: {e}")
        else:
            bad = check_log(got)
            if bad:
                outcome = ("invalid", f"read_log returned a log the writer refuses: {bad}")
            elif logs_identical(art.ref, got):
                outcome = ("identical", "")
            else:
                outcome = ("valid_different", "")
        _classify(counts, desc, [outcome])
    counts.seconds = time.perf_counter() - t
    return counts


# ---- shard payloads (valid CRCs and headers; every mutation breaks the format)

_BAD_FLOATS = (math.nan, math.inf, -math.inf, 1e300, -3e7)


def _mutate_npz(arrays: dict[str, np.ndarray], meta: dict[str, Any], rng: random.Random) -> str | None:
    key = rng.choice(sorted(arrays))
    arr = arrays[key]
    spec_dtype, spec_shape = shard_mod._NPZ_SPECS[key]
    op = rng.choice(("dtype", "axis", "empty", "value", "delete", "special", "special"))
    if op == "dtype":
        kind = arr.dtype.kind
        arrays[key] = arr.astype({"f": np.int64, "i": np.float64, "U": "S", "b": np.int8}[kind]) \
            if kind != "f" or len(spec_dtype) == 1 else arr.astype(np.float64 if arr.dtype == np.float32
                                                                     else np.float32)
        return f"{key}: dtype {arr.dtype} -> {arrays[key].dtype}"
    if op == "axis":
        arrays[key] = arr[..., None]
        return f"{key}: extra axis"
    if op == "empty" and None not in spec_shape:
        arrays[key] = arr.reshape(-1)[:0] if arr.ndim else arr.reshape(1)
        return f"{key}: shape {arr.shape} -> {arrays[key].shape}"
    if op == "value" and arr.dtype.kind == "f" and arr.size:
        new = arr.copy()
        v = rng.choice(_BAD_FLOATS)
        with np.errstate(over="ignore"):
            new.reshape(-1)[rng.randrange(new.size)] = v
        arrays[key] = new
        return f"{key}: a value -> {v}"
    if op == "delete":
        del arrays[key]
        return f"{key}: deleted"
    # format-specific value errors
    valid = arrays["world.agent_valid"]
    present = np.flatnonzero(valid.any(0))
    absent = np.flatnonzero(~valid.any(0))
    choice = rng.choice(("offsets", "command", "type", "size", "valid", "layer"))
    if choice == "offsets":
        k = rng.choice(("lane_center_offsets", "world.map_poly_offsets"))
        off = arrays[k].copy()
        how = rng.choice(("last+1", "first=1", "reverse"))
        if how == "last+1":
            off[-1] += 1
        elif how == "first=1":
            off[0] = 1
        elif len(off) > 2 and off[1] != off[-1]:
            off[1:] = off[1:][::-1]
        else:
            off[-1] += 1
        arrays[k] = off
        return f"{k}: {how}"
    if choice == "command":
        v = rng.choice((4, -1, 99))
        arrays["obs.driving_command"] = np.array(v, np.int64)
        return f"obs.driving_command -> {v}"
    if choice == "type" and len(present):
        t = arrays["world.agent_types"].copy()
        t[rng.choice(present)] = "car"
        arrays["world.agent_types"] = t
        return "agent type -> car"
    if choice == "size" and len(present):
        st = arrays["world.agent_states"].copy()
        k = rng.choice(present)
        f = rng.choice(np.flatnonzero(valid[:, k]))
        v = rng.choice((0.0, -1.0, 150.0))
        st[f, k, rng.choice((3, 4))] = v
        arrays["world.agent_states"] = st
        return f"agent box size -> {v}"
    if choice == "valid" and len(absent):
        va = valid.copy()
        va[rng.randrange(va.shape[0]), rng.choice(absent)] = True
        arrays["world.agent_valid"] = va
        return "padded agent slot made valid"
    if choice == "layer" and arrays["world.map_poly_layer"].size:
        lay = arrays["world.map_poly_layer"].astype("<U16")
        lay[rng.randrange(lay.size)] = "FOO"
        arrays["world.map_poly_layer"] = lay
        return "map layer -> FOO"
    return None


def _mutate_json(meta: dict[str, Any], rng: random.Random) -> tuple[bytes, str]:
    op = rng.choice(("delete", "type", "version", "t0", "scene_id", "num_agents", "ego", "ego", "empty", "bytes"))
    if op == "delete":
        k = rng.choice(sorted(meta))
        del meta[k]
        return json.dumps(meta).encode(), f"json: {k} deleted"
    if op == "type":
        k = rng.choice(sorted(meta))
        wrong = {str: (None, 3, [], True), int: (None, "7", 1.5, True, []), dict: (None, [], "x", 3)}
        v = rng.choice(wrong[type(meta[k])])
        meta[k] = v
        return json.dumps(meta).encode(), f"json: {k} -> {v!r}"
    if op == "version":
        v = rng.choice((1, 3, "2", True, None))
        meta["format_version"] = v
        return json.dumps(meta).encode(), f"json: format_version -> {v!r}"
    if op == "t0":
        d = rng.choice((1, -1, -meta["t0_ns"] - 5))
        meta["t0_ns"] += d
        return json.dumps(meta).encode(), f"json: t0_ns {d:+d}"
    if op == "scene_id":
        meta["scene_id"] = rng.choice((meta["scene_id"] + "x", "other__" + str(meta["t0_ns"]), ""))
        return json.dumps(meta).encode(), f"json: scene_id -> {meta['scene_id']!r}"
    if op == "num_agents":
        meta["num_agents"] += rng.choice((1, -1, -100))
        return json.dumps(meta).encode(), f"json: num_agents -> {meta['num_agents']}"
    if op == "ego":
        k = rng.choice(sorted(meta["ego"]))
        how = rng.choice(("value", "value", "delete", "add"))
        if how == "delete":
            del meta["ego"][k]
        elif how == "add":
            meta["ego"]["foo_m"] = 1.0
        else:
            bad = (-150.0, 1e300, "4.5", True, None, math.nan) if k == "rear_axle_to_center_m" else \
                (0.0, -1.0, 1e300, 150.0, "4.5", True, None, math.nan)
            meta["ego"][k] = rng.choice(bad)
        return json.dumps(meta).encode(), f"json: ego.{k} {how}"
    if op == "empty":
        k = rng.choice(("split", "log_id"))
        meta[k] = ""
        return json.dumps(meta).encode(), f"json: {k} -> ''"
    text = json.dumps(meta).encode()
    how = rng.choice(("utf8", "truncate", "list"))
    if how == "utf8":
        return b"\xff\xfe" + text, "json: invalid utf-8"
    if how == "truncate":
        return text[:rng.randrange(len(text))], "json: truncated"
    return json.dumps([meta]).encode(), "json: a list"


def _mutate_jpeg(jpeg: bytes, rng: random.Random) -> tuple[bytes, str]:
    op = rng.choice(("empty", "random", "png", "no eoi", "zero width", "cut", "no soi"))
    if op == "empty":
        return b"", op
    if op == "random":
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))), op
    if op == "png":
        return b"\x89PNG\r\n\x1a\n" + jpeg[8:], op
    if op == "no eoi":
        return jpeg[:-2], op
    if op == "zero width":
        at = next(i for i in range(2, len(jpeg) - 9) if jpeg[i] == 0xFF and jpeg[i + 1] in (0xC0, 0xC1, 0xC2))
        return jpeg[:at + 7] + b"\0\0" + jpeg[at + 9:], op
    if op == "cut":
        sos = jpeg.find(b"\xff\xda")
        at = rng.randrange(2, max(3, sos)) if rng.random() < 0.5 else rng.randrange(sos + 4, len(jpeg) - 2)
        return jpeg[:at], f"cut at {at}"
    return jpeg[2:], op


def mutate_shard_payload(art: ShardArtifact, rng: random.Random) -> tuple[list[tuple[str, list[bytes]]], str]:
    rows = [(k, list(p)) for k, p in art.rows]
    r = rng.randrange(len(rows))
    key, payloads = rows[r]
    x = rng.random()
    if x < 0.55:
        with np.load(io.BytesIO(payloads[M_NPZ]), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(payloads[M_JSON])
        desc = None
        while desc is None:
            desc = _mutate_npz(arrays, meta, rng)
        payloads[M_NPZ] = npz_bytes(arrays, compresslevel=1)
    elif x < 0.8:
        payloads[M_JSON], desc = _mutate_json(json.loads(payloads[M_JSON]), rng)
    elif x < 0.92:
        m = rng.choice((M_CAM0, M_CAM0 + 1, M_FUTURE))
        payloads[m], desc = _mutate_jpeg(payloads[m], rng)
        desc = f"{MEMBERS[m]}: {desc}"
    else:
        op = rng.choice(("rename", "swap"))
        if op == "rename":
            key = rng.choice((key + "x", "other__" + key.rpartition("__")[2], key.upper()))
            desc = f"member names -> {key}"
        else:  # two members of different kinds trade places (names stay in order)
            a, b = rng.choice(((M_NPZ, M_JSON), (M_NPZ, M_CAM0), (M_JSON, M_FUTURE)))
            payloads[a], payloads[b] = payloads[b], payloads[a]
            desc = f"payloads of {MEMBERS[a]} and {MEMBERS[b]} swapped"
    rows[r] = (key, payloads)
    return rows, f"scene {r}: {desc}"


def fuzz_shard_payload(n: int, seed: int, work: Path) -> Counts:
    art = make_shard_artifact(work)
    rng = random.Random(seed)
    counts = Counts("shard-payload")
    t = time.perf_counter()
    for _ in range(n):
        rows, desc = mutate_shard_payload(art, rng)
        shard_mod._write_members(art.tar, rows, atomic=False)
        _classify(counts, desc, read_shard_everywhere(art))
    _restore(art)
    counts.seconds = time.perf_counter() - t
    return counts


FUZZERS: dict[str, Callable[[int, int, Path], Counts]] = {
    "log": fuzz_log, "shard": fuzz_shard, "index": fuzz_index, "log-payload": fuzz_log_payload,
    "shard-payload": fuzz_shard_payload,
}


def run_kind(kind: str, n: int, seed: int, work: Path) -> Counts:
    d = work / kind
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    return FUZZERS[kind](n, seed, d)


def check_counts(c: Counts) -> None:
    assert c.unhandled == 0, f"{c.line()}\n" + "\n".join(c.examples)
    assert c.different == 0, f"{c.line()}\n" + "\n".join(c.examples)
    assert c.invalid == 0, f"{c.line()}\n" + "\n".join(c.examples)
    if c.kind == "shard-payload":  # every mutation breaks the format: all must be refused
        assert c.rejected == c.mutations, f"{c.line()}\n" + "\n".join(c.examples)


# ------------------------------------------------------------------------------------------------ the tests

SUITE_MUTATIONS = {"log": 300, "shard": 300, "index": 300, "log-payload": 200, "shard-payload": 200}


@pytest.mark.parametrize("kind", KINDS)
def test_fuzz(kind: str, tmp_path: Path) -> None:
    c = run_kind(kind, SUITE_MUTATIONS[kind], SEED, tmp_path)
    print(c.line())
    check_counts(c)
    assert c.mutations == SUITE_MUTATIONS[kind]
    if kind in ("log", "shard", "index"):
        assert c.rejected > 0.9 * c.mutations  # byte damage is caught, not merely harmless
