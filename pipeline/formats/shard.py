"""Scene shards: WebDataset-layout tar files plus a sidecar offset index, and a random-access dataset.

Per scene ``<key>`` (see :func:`pipeline.scenes.scene_key`) a shard holds, in this order:

* ``<key>.npz``: zlib-compressed, fixed-shape arrays (agents padded to ``max_agents`` with masks; map ragged with
  offsets); no pickle;
* ``<key>.json``: ids, times, split, ego dimensions, format version;
* ``<key>.cam_f0_m05.jpg`` and ``<key>.cam_f0_t0.jpg``: the model's input frames (t0-0.5 s, t0), never re-encoded;
* ``<key>.cam_f0_p05.jpg``: the future frame (t0+0.5 s), a training target.

``<shard>.idx.npy`` is an int64 array (scenes, members, 3) of (offset, size, CRC-32) per member (columns
:class:`IndexCol`) for random access with ``os.pread``; every read checks the member's tar header and CRC, so a
damaged byte anywhere in a member or its header is an error naming the shard, scene and member, never a silently
different scene. Tars are written deterministically (fixed mtime/uid/gid/mode), so identical scenes give identical
bytes.
"""

from __future__ import annotations

import io
import json
import os
import tarfile
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any, Final

import numpy as np

from dawam_core.io import ArtifactError, atomic_path, atomic_save_npy, inside, npz_bytes, safe_name, sha256_file
from dawam_core.manifest import read_manifest
from pipeline.types import (
    FUTURE_POSES,
    HISTORY_STEPS,
    DrivingCommand,
    EgoCol,
    EgoSpec,
    EgoStatusCol,
    Observation,
    PlainScene,
    Scene,
)

SHARD_FORMAT_VERSION: Final[int] = 2  # 2: the index carries a CRC-32 per member
MEMBERS: Final[tuple[str, ...]] = ("npz", "json", "cam_f0_m05.jpg", "cam_f0_t0.jpg", "cam_f0_p05.jpg")
M_NPZ, M_JSON, M_CAM0, M_CAM1, M_FUTURE = range(len(MEMBERS))

_FLOAT32_WORLD = ("agent_states", "map_poly_xy", "centerline")


class IndexCol(IntEnum):
    """Columns of a shard index entry."""

    OFFSET = 0  # byte offset of the member's data in the tar (its 512-byte header precedes it)
    SIZE = 1
    CRC32 = 2


class ShardError(ArtifactError):
    """A shard or index is malformed; the message names the file and scene."""


def _check_array(arr: np.ndarray, shape: tuple[int, ...], name: str, where: str) -> None:
    if arr.shape != shape:
        raise ShardError(f"{where}: '{name}' has shape {arr.shape}, expected {shape}")
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ShardError(f"{where}: '{name}' holds NaN/inf")


def encode_scene(scene: Scene) -> list[bytes]:
    """Scene → member payloads in :data:`MEMBERS` order."""
    arrays: dict[str, np.ndarray] = {
        "obs.ego_history": scene.obs.ego_history,
        "obs.ego_status": scene.obs.ego_status,
        "obs.driving_command": np.array(scene.obs.driving_command, np.int64),
        "expert_future": scene.expert_future,
        "expert_future_10hz": scene.expert_future_10hz,
        "world_from_scene": np.asarray(scene.world_from_scene, np.float64),
        "lane_center_xy": scene.lane_center_xy,
        "lane_center_offsets": scene.lane_center_offsets,
        "lane_center_id": scene.lane_center_id,
    }
    for k, v in scene.world.to_arrays().items():
        # float32 in the scene frame keeps ~1e-5 m resolution within the 100 m map radius
        arrays[f"world.{k}"] = v.astype(np.float32) if k in _FLOAT32_WORLD else v
    buf = npz_bytes(arrays, compresslevel=1)  # fast deflate: padded agent slots are mostly zeros
    meta = {
        "format_version": SHARD_FORMAT_VERSION,
        "scene_id": scene.obs.scene_id,
        "log_id": scene.obs.log_id,
        "t0_ns": scene.obs.t0_ns,
        "split": scene.split,
        "ego": {
            "length_m": scene.ego_spec.length_m,
            "width_m": scene.ego_spec.width_m,
            "height_m": scene.ego_spec.height_m,
            "rear_axle_to_center_m": scene.ego_spec.rear_axle_to_center_m,
            "wheel_base_m": scene.ego_spec.wheel_base_m,
        },
        "num_agents": int(np.count_nonzero(scene.world.agent_valid.any(0))),
    }
    js = json.dumps(meta, sort_keys=True).encode()
    return [buf, js, scene.obs.camera_jpegs[0], scene.obs.camera_jpegs[1], scene.future_jpeg]


_OBS_KEYS: Final[tuple[str, ...]] = ("obs.ego_history", "obs.ego_status", "obs.driving_command")
_SCENE_KEYS: Final[tuple[str, ...]] = _OBS_KEYS + (
    "expert_future", "expert_future_10hz", "world_from_scene", "lane_center_xy", "lane_center_offsets",
    "lane_center_id")


def _load_npz(data: bytes, where: str, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """The npz member's arrays (only ``keys`` when given: members are decompressed on access)."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            missing = [k for k in keys or () if k not in z.files]
            if missing:
                raise ShardError(f"{where}: npz member lacks arrays {missing}")
            return {k: z[k] for k in (z.files if keys is None else keys)}
    except ShardError:
        raise
    except Exception as e:  # noqa: BLE001 - report any corruption with its location
        raise ShardError(f"{where}: unreadable npz member ({type(e).__name__}: {e})") from None


_META_TYPES: Final[dict[str, type | tuple[type, ...]]] = {
    "scene_id": str, "log_id": str, "t0_ns": int, "split": str, "ego": dict, "num_agents": int}


def _load_meta(data: bytes, where: str) -> dict[str, Any]:
    try:
        meta = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ShardError(f"{where}: unreadable json member ({e})") from None
    if not isinstance(meta, dict):
        raise ShardError(f"{where}: json member is a {type(meta).__name__}, expected an object")
    if meta.get("format_version") != SHARD_FORMAT_VERSION:
        raise ShardError(f"{where}: shard format version {meta.get('format_version')} != {SHARD_FORMAT_VERSION}")
    for key, tp in _META_TYPES.items():
        if not isinstance(meta.get(key), tp) or isinstance(meta.get(key), bool):
            raise ShardError(f"{where}: json member field '{key}' is {meta.get(key)!r}, expected {tp.__name__}")
    try:
        EgoSpec(**meta["ego"])
    except (TypeError, ValueError) as e:
        raise ShardError(f"{where}: json member field 'ego': {e}") from None
    return meta


def _observation(arr: dict[str, np.ndarray], meta: dict[str, Any], payloads: Sequence[bytes]) -> Observation:
    where = f"scene {meta['scene_id']}"
    _check_array(arr["obs.ego_history"], (HISTORY_STEPS, len(EgoCol)), "obs.ego_history", where)
    _check_array(arr["obs.ego_status"], (len(EgoStatusCol),), "obs.ego_status", where)
    cmd = arr["obs.driving_command"]
    if cmd.shape != () or int(cmd) not in {c.value for c in DrivingCommand}:
        raise ShardError(f"{where}: 'obs.driving_command' is {cmd!r}, expected one of {[c.value for c in DrivingCommand]}")
    return Observation(
        scene_id=meta["scene_id"], log_id=meta["log_id"], t0_ns=int(meta["t0_ns"]),
        camera_jpegs=(payloads[M_CAM0], payloads[M_CAM1]),
        ego_history=arr["obs.ego_history"], ego_status=arr["obs.ego_status"],
        driving_command=int(arr["obs.driving_command"]),
    )


def decode_observation(payloads: Sequence[bytes], where: str = "<scene>") -> Observation:
    """Only the observation part: the npz, json and the two input frames (no future member is touched)."""
    return _observation(_load_npz(payloads[M_NPZ], where, _OBS_KEYS), _load_meta(payloads[M_JSON], where), payloads)


def decode_scene(payloads: Sequence[bytes], where: str = "<scene>") -> Scene:
    arr = _load_npz(payloads[M_NPZ], where)
    meta = _load_meta(payloads[M_JSON], where)
    missing = [k for k in _SCENE_KEYS if k not in arr]
    if missing:
        raise ShardError(f"{where}: npz member lacks arrays {missing}")
    _check_array(arr["expert_future"], (FUTURE_POSES, 3), "expert_future", where)
    _check_array(arr["expert_future_10hz"], (arr["expert_future_10hz"].shape[0], 3), "expert_future_10hz", where)
    _check_array(arr["world_from_scene"], (3,), "world_from_scene", where)
    try:
        world = PlainScene.from_arrays({k[6:]: v for k, v in arr.items() if k.startswith("world.")}, source=where)
    except ValueError as e:
        raise ShardError(str(e)) from None
    return Scene(
        obs=_observation(arr, meta, payloads), expert_future=arr["expert_future"],
        expert_future_10hz=arr["expert_future_10hz"], future_jpeg=payloads[M_FUTURE], world=world,
        world_from_scene=arr["world_from_scene"], lane_center_xy=arr["lane_center_xy"],
        lane_center_offsets=arr["lane_center_offsets"], lane_center_id=arr["lane_center_id"],
        ego_spec=EgoSpec(**meta["ego"]), split=meta["split"],
    )


def write_shard(path: str | Path, scenes: Sequence[Scene]) -> np.ndarray:
    """Write scenes to ``path`` (tar) and ``path.idx.npy`` atomically; returns the index array."""
    path = Path(path)
    index = np.zeros((len(scenes), len(MEMBERS), len(IndexCol)), np.int64)
    with atomic_path(path) as tmp:
        with tarfile.open(tmp, "w", format=tarfile.USTAR_FORMAT) as tar:
            for i, scene in enumerate(scenes):
                key = scene.obs.scene_id
                for m, (suffix, data) in enumerate(zip(MEMBERS, encode_scene(scene))):
                    info = tarfile.TarInfo(f"{key}.{suffix}")
                    info.size = len(data)
                    info.mtime = 0
                    info.mode = 0o644
                    info.uid = info.gid = 0
                    info.uname = info.gname = ""
                    tar.addfile(info, io.BytesIO(data))
                    index[i, m] = (tar.offset - _padded(len(data)), len(data), zlib.crc32(data))
    atomic_save_npy(index_path(path), index)
    return index


def _padded(n: int) -> int:
    return (n + tarfile.BLOCKSIZE - 1) // tarfile.BLOCKSIZE * tarfile.BLOCKSIZE


def index_path(shard: str | Path) -> Path:
    shard = Path(shard)
    return shard.with_name(shard.name + ".idx.npy")


def load_index(shard: str | Path, num_scenes: int | None = None) -> np.ndarray:
    """The shard's index, checked against the tar: shape, dtype, every member inside the file and in order, CRCs
    in range, and ``num_scenes`` rows when given (the count the manifest records)."""
    shard = Path(shard)
    p = index_path(shard)
    try:
        idx = np.load(p, allow_pickle=False)
    except FileNotFoundError:
        raise ShardError(f"{shard}: missing index {p.name}") from None
    except Exception as e:  # noqa: BLE001 - any unreadable index is named, not raised raw
        raise ShardError(f"{p}: unreadable index ({type(e).__name__}: {e})") from None
    want = (len(MEMBERS), len(IndexCol))
    if idx.ndim != 3 or idx.shape[1:] != want or idx.dtype != np.int64:
        raise ShardError(f"{p}: index is {idx.dtype} {idx.shape}, expected int64 (scenes, {want[0]}, {want[1]}) "
                         f"(shard format {SHARD_FORMAT_VERSION}; re-run convert for shards of an older format)")
    if num_scenes is not None and len(idx) != num_scenes:
        raise ShardError(f"{p}: index has {len(idx)} scenes, the manifest says {num_scenes}")
    try:
        file_size = shard.stat().st_size
    except FileNotFoundError:
        raise ShardError(f"{shard}: shard file listed in the manifest is missing") from None
    flat = idx.reshape(-1, len(IndexCol))
    off, size, crc = flat[:, IndexCol.OFFSET], flat[:, IndexCol.SIZE], flat[:, IndexCol.CRC32]
    if flat.size:
        bad = (off < tarfile.BLOCKSIZE) | (size < 0) | (off + size > file_size) | (off % tarfile.BLOCKSIZE != 0) \
            | (crc < 0) | (crc > 0xFFFFFFFF)
        bad[1:] |= off[1:] < off[:-1] + size[:-1] + tarfile.BLOCKSIZE  # members follow each other, never overlap
        if bad.any():
            r = int(np.argmax(bad))
            raise ShardError(f"{p}: entry (scene {r // len(MEMBERS)}, member {MEMBERS[r % len(MEMBERS)]}) has offset "
                             f"{int(off[r])}, size {int(size[r])}, crc {int(crc[r])}: outside {shard.name} "
                             f"({file_size} bytes) or out of order")
    return idx


class ShardReader:
    """Reads scenes of one shard through its index with ``os.pread``; every member is checked on read (its tar
    header names it and carries its size, its bytes match the CRC-32 the index recorded).

    The file is opened lazily per process, so a reader may be pickled into DataLoader workers.
    """

    def __init__(self, path: str | Path, num_scenes: int | None = None, scene_ids: Sequence[str] | None = None):
        self.path = Path(path)
        self.index = load_index(self.path, num_scenes)
        self.scene_ids = tuple(scene_ids) if scene_ids is not None else None
        if self.scene_ids is not None and len(self.scene_ids) != len(self.index):
            raise ShardError(f"{self.path}: {len(self.scene_ids)} scene ids listed, index has {len(self.index)}")
        self._fd: int | None = None
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.index)

    def __getstate__(self) -> dict[str, Any]:
        return self.__dict__ | {"_fd": None}

    def _file(self) -> int:
        if self._fd is None or os.getpid() != self._pid:  # never reuse a descriptor across fork
            self._fd, self._pid = os.open(self.path, os.O_RDONLY), os.getpid()
        return self._fd

    def where(self, row: int) -> str:
        sid = self.scene_ids[row] if self.scene_ids is not None else f"row {row}"
        return f"{self.path}: scene {sid}"

    def payloads(self, row: int, members: Sequence[int] = tuple(range(len(MEMBERS)))) -> list[bytes]:
        if not 0 <= row < len(self.index):
            raise IndexError(f"{self.path}: scene row {row} out of range (0..{len(self.index) - 1})")
        fd = self._file()
        out = []
        for m in members:
            off, size, crc = (int(v) for v in self.index[row, m])
            raw = os.pread(fd, size + tarfile.BLOCKSIZE, off - tarfile.BLOCKSIZE)
            if len(raw) != size + tarfile.BLOCKSIZE:
                raise ShardError(f"{self.where(row)}: member {MEMBERS[m]} truncated (file shorter than its index)")
            try:
                hdr = tarfile.TarInfo.frombuf(raw[:tarfile.BLOCKSIZE], "utf-8", "surrogateescape")
            except tarfile.TarError as e:
                raise ShardError(f"{self.where(row)}: damaged tar header of member {MEMBERS[m]} ({e})") from None
            key, _, suffix = hdr.name.partition(".")
            if suffix != MEMBERS[m] or hdr.size != size or (self.scene_ids is not None and key != self.scene_ids[row]):
                raise ShardError(f"{self.where(row)}: tar header says {hdr.name!r} ({hdr.size} bytes), the index "
                                 f"expects member {MEMBERS[m]} ({size} bytes)")
            data = raw[tarfile.BLOCKSIZE:]
            if zlib.crc32(data) != crc:
                raise ShardError(f"{self.where(row)}: member {hdr.name} is corrupt (CRC-32 differs from the index)")
            out.append(data)
        return out

    def scene(self, row: int) -> Scene:
        scene = decode_scene(self.payloads(row), where=self.where(row))
        if self.scene_ids is not None and scene.obs.scene_id != self.scene_ids[row]:
            raise ShardError(f"{self.where(row)}: holds scene {scene.obs.scene_id!r}")
        return scene

    def close(self) -> None:
        if self._fd is not None and os.getpid() == self._pid:
            os.close(self._fd)
        self._fd = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


def iter_shard(path: str | Path, num_scenes: int | None = None, scene_ids: Sequence[str] | None = None
               ) -> Iterator[Scene]:
    """Stream the scenes of one shard in order, every member checked (see :class:`ShardReader`)."""
    reader = ShardReader(path, num_scenes, scene_ids)
    try:
        for row in range(len(reader)):
            yield reader.scene(row)
    finally:
        reader.close()


@dataclass(frozen=True)
class ShardEntry:
    path: Path
    split: str
    log_id: str
    num_scenes: int
    scene_ids: tuple[str, ...]


def list_shards(shard_dir: str | Path, split: str | None = None) -> list[ShardEntry]:
    """Shards of a convert output directory in manifest order, optionally of one split.

    The manifest's shard table is validated: every field present and typed, file paths inside ``shard_dir``, split
    and log names safe as file names, scene counts matching the id lists, and scene ids unique across shards.
    """
    shard_dir = Path(shard_dir)
    man = read_manifest(shard_dir, stage="convert")
    where = f"{shard_dir / 'manifest.json'}"
    if man.get("shard_format_version") != SHARD_FORMAT_VERSION:
        raise ShardError(f"{where}: shard_format_version {man.get('shard_format_version')} is not "
                         f"{SHARD_FORMAT_VERSION}; re-run convert with this version of the toolkit")
    table = man.get("shards")
    if not isinstance(table, list):
        raise ShardError(f"{where}: 'shards' must be a list")
    out, seen = [], {}
    for n, s in enumerate(table):
        at = f"{where}: shards[{n}]"
        if not isinstance(s, dict):
            raise ShardError(f"{at} is not an object")
        try:
            sp = safe_name(s.get("split"), "split")
            safe_name(s.get("log_id"), "log_id")
            path = inside(shard_dir, s.get("file", ""), "file")
            ids = s.get("scene_ids")
            if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
                raise ArtifactError("'scene_ids' must be a list of strings")
            if s.get("num_scenes") != len(ids):
                raise ArtifactError(f"'num_scenes' is {s.get('num_scenes')!r} but {len(ids)} scene ids are listed")
        except (ArtifactError, TypeError) as e:
            raise ShardError(f"{at}: {e}") from None
        for sid in ids:
            if sid in seen:
                raise ShardError(f"{where}: scene id {sid!r} appears in {seen[sid]} and {s['file']} (the same log "
                                 "converted twice under two names?)")
            seen[sid] = s["file"]
        if split is not None and sp != split:
            continue
        out.append(ShardEntry(path=path, split=sp, log_id=s["log_id"], num_scenes=len(ids), scene_ids=tuple(ids)))
    return out


class SceneDataset:
    """Random access over the scenes of a shard directory; safe with multi-worker DataLoaders.

    Every shard's index is checked against the manifest when the dataset is built, and every member against its
    CRC when it is read. ``dataset[i]`` returns a :class:`Scene`; :meth:`observation` returns only the
    :class:`Observation`.
    """

    def __init__(self, shard_dir: str | Path, split: str | None = None):
        self.shard_dir = Path(shard_dir)
        self.split = split
        self.shards = list_shards(shard_dir, split)
        self._readers = [ShardReader(s.path, s.num_scenes, s.scene_ids) for s in self.shards]
        self._rows = [(si, r) for si, rd in enumerate(self._readers) for r in range(len(rd))]
        self.scene_ids = [sid for s in self.shards for sid in s.scene_ids]

    def __len__(self) -> int:
        return len(self._rows)

    def _payloads(self, i: int, members: Sequence[int]) -> list[bytes]:
        if not 0 <= i < len(self._rows):
            raise IndexError(f"scene index {i} out of range (0..{len(self._rows) - 1})")
        si, r = self._rows[i]
        return self._readers[si].payloads(r, members)

    def where(self, i: int) -> str:
        si, r = self._rows[i]
        return self._readers[si].where(r)

    def __getitem__(self, i: int) -> Scene:
        return decode_scene(self._payloads(i, range(len(MEMBERS))), where=self.where(i))

    def targets(self, i: int) -> tuple[Observation, np.ndarray, bytes]:
        """(observation, expert_future (8, 3), future_jpeg) without decoding the world arrays (training reads)."""
        p = self._payloads(i, range(len(MEMBERS)))
        where = self.where(i)
        arr = _load_npz(p[M_NPZ], where, _OBS_KEYS + ("expert_future",))  # one parse of the npz
        _check_array(arr["expert_future"], (FUTURE_POSES, 3), "expert_future", where)
        return _observation(arr, _load_meta(p[M_JSON], where), p), arr["expert_future"], p[M_FUTURE]

    def observation(self, i: int) -> Observation:
        return decode_observation(self._payloads(i, (M_NPZ, M_JSON, M_CAM0, M_CAM1)), where=self.where(i))

    def shard_of(self, i: int) -> tuple[int, int]:
        """(shard position, row within shard) of scene ``i``."""
        return self._rows[i]

    def close(self) -> None:
        for rd in self._readers:
            rd.close()


def shard_entry(root: str | Path, rel: str, scenes: Sequence[Scene], split: str, log_id: str,
                dataset: str = "") -> dict[str, Any]:
    """The manifest row of a shard written at ``root/rel``: what :func:`list_shards` validates and readers rely on."""
    path = Path(root) / rel
    return {"file": rel, "split": safe_name(split, "split"), "log_id": safe_name(log_id, "log_id"),
            "dataset": dataset, "num_scenes": len(scenes), "scene_ids": [s.obs.scene_id for s in scenes],
            "shard_sha256": sha256_file(path), "index_sha256": sha256_file(index_path(path)),
            "shard_bytes": path.stat().st_size}


def write_shard_dir(root: str | Path, groups: Sequence[tuple[str, str, Sequence[Scene]]]) -> Path:
    """A shard directory from scenes in memory, readable like ``convert``'s output: ``groups`` are
    ``(split, log_id, scenes)``, one shard each (for scenes built in code rather than cut from logs)."""
    from dawam_core.manifest import write_manifest

    root = Path(root)
    rows = []
    for split, log_id, scenes in groups:
        rel = f"shards/{safe_name(split, 'split')}/{safe_name(log_id, 'log_id')}.tar"
        write_shard(root / rel, scenes)
        rows.append(shard_entry(root, rel, scenes, split, log_id))
    write_manifest(root, stage="convert", config={}, inputs={}, counts={"scenes": sum(r["num_scenes"] for r in rows)},
                   extra={"shard_format_version": SHARD_FORMAT_VERSION, "shards": rows})
    return root
