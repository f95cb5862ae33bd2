"""Scene shards: WebDataset-layout tar files plus a sidecar offset index, and a random-access dataset.

Per scene ``<key>`` (see :func:`pipeline.scenes.scene_key`) a shard holds, in this order:

* ``<key>.npz``: zlib-compressed, fixed-shape arrays (agents padded to ``max_agents`` with masks; map ragged with
  offsets); no pickle;
* ``<key>.json``: ids, times, split, ego dimensions, format version;
* ``<key>.cam_f0_m05.jpg`` and ``<key>.cam_f0_t0.jpg``: the model's input frames (t0-0.5 s, t0), never re-encoded;
* ``<key>.cam_f0_p05.jpg``: the future frame (t0+0.5 s), a training target.

``<shard>.idx.npy`` is an int64 array (scenes, members, 2) of (offset, size) into the tar for random access with
``os.pread``. Tars are written deterministically (fixed mtime/uid/gid/mode), so identical scenes give identical
bytes.
"""

from __future__ import annotations

import io
import json
import os
import tarfile
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from pipeline.common import atomic_path, read_manifest
from pipeline.types import EgoSpec, Observation, PlainScene, Scene

SHARD_FORMAT_VERSION: Final[int] = 1
MEMBERS: Final[tuple[str, ...]] = ("npz", "json", "cam_f0_m05.jpg", "cam_f0_t0.jpg", "cam_f0_p05.jpg")
M_NPZ, M_JSON, M_CAM0, M_CAM1, M_FUTURE = range(len(MEMBERS))

_FLOAT32_WORLD = ("agent_states", "map_poly_xy", "centerline")


class ShardError(ValueError):
    """A shard or index is malformed; the message names the file and scene."""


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
    buf = _npz_bytes(arrays)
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
    return [buf.getvalue(), js, scene.obs.camera_jpegs[0], scene.obs.camera_jpegs[1], scene.future_jpeg]


def _npz_bytes(arrays: dict[str, np.ndarray]) -> io.BytesIO:
    """An .npz (zip of .npy members) with fast deflate: padded agent slots are mostly zeros. Entries carry a fixed
    timestamp and zlib is deterministic, so identical scenes give identical bytes; ``np.load`` reads it."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(arr), allow_pickle=False)
            zf.writestr(info, member.getvalue(), compresslevel=1)
    return buf


_OBS_KEYS: Final[tuple[str, ...]] = ("obs.ego_history", "obs.ego_status", "obs.driving_command")


def _load_npz(data: bytes, where: str, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """The npz member's arrays (only ``keys`` when given: members are decompressed on access)."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in (z.files if keys is None else keys)}
    except Exception as e:  # noqa: BLE001 - report any corruption with its location
        raise ShardError(f"{where}: unreadable npz member ({type(e).__name__}: {e})") from None


def _load_meta(data: bytes, where: str) -> dict[str, Any]:
    try:
        meta = json.loads(data)
    except json.JSONDecodeError as e:
        raise ShardError(f"{where}: unreadable json member ({e})") from None
    if meta.get("format_version") != SHARD_FORMAT_VERSION:
        raise ShardError(f"{where}: shard format version {meta.get('format_version')} != {SHARD_FORMAT_VERSION}")
    return meta


def _observation(arr: dict[str, np.ndarray], meta: dict[str, Any], payloads: Sequence[bytes]) -> Observation:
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
    world = PlainScene.from_arrays({k[6:]: v for k, v in arr.items() if k.startswith("world.")}, source=where)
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
    index = np.zeros((len(scenes), len(MEMBERS), 2), np.int64)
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
                    index[i, m] = (tar.offset - _padded(len(data)), len(data))
    with atomic_path(index_path(path)) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, index, allow_pickle=False)
    return index


def _padded(n: int) -> int:
    return (n + tarfile.BLOCKSIZE - 1) // tarfile.BLOCKSIZE * tarfile.BLOCKSIZE


def index_path(shard: str | Path) -> Path:
    shard = Path(shard)
    return shard.with_name(shard.name + ".idx.npy")


def load_index(shard: str | Path) -> np.ndarray:
    p = index_path(shard)
    try:
        idx = np.load(p, allow_pickle=False)
    except FileNotFoundError:
        raise ShardError(f"{shard}: missing index {p.name}") from None
    except Exception as e:  # noqa: BLE001
        raise ShardError(f"{p}: unreadable index ({e})") from None
    if idx.ndim != 3 or idx.shape[1:] != (len(MEMBERS), 2):
        raise ShardError(f"{p}: index shape {idx.shape}, expected (scenes, {len(MEMBERS)}, 2)")
    return idx


def iter_shard(path: str | Path) -> Iterator[Scene]:
    """Stream the scenes of one shard in order (no index needed)."""
    path = Path(path)
    with tarfile.open(path, "r") as tar:
        group: dict[str, bytes] = {}
        key = None
        for member in tar:
            k, _, suffix = member.name.partition(".")
            if key is not None and k != key:
                yield _decode_group(group, path, key)
                group = {}
            key = k
            f = tar.extractfile(member)
            group[suffix] = f.read() if f else b""
        if key is not None:
            yield _decode_group(group, path, key)


def _decode_group(group: dict[str, bytes], path: Path, key: str) -> Scene:
    missing = [m for m in MEMBERS if m not in group]
    if missing:
        raise ShardError(f"{path}: scene {key} lacks members {missing}")
    return decode_scene([group[m] for m in MEMBERS], where=f"{path}:{key}")


@dataclass(frozen=True)
class ShardEntry:
    path: Path
    split: str
    log_id: str
    num_scenes: int
    scene_ids: tuple[str, ...]


def list_shards(shard_dir: str | Path, split: str | None = None) -> list[ShardEntry]:
    """Shards of a convert output directory in manifest order, optionally of one split."""
    shard_dir = Path(shard_dir)
    man = read_manifest(shard_dir)
    out = []
    for s in man.get("shards", []):
        if split is not None and s["split"] != split:
            continue
        out.append(ShardEntry(path=shard_dir / s["file"], split=s["split"], log_id=s["log_id"],
                              num_scenes=int(s["num_scenes"]), scene_ids=tuple(s["scene_ids"])))
    return out


class SceneDataset:
    """Random access over the scenes of a shard directory; safe with multi-worker DataLoaders.

    File descriptors are opened lazily per process (none cross a ``fork``) and members are read with ``os.pread``.
    ``dataset[i]`` returns a :class:`Scene`; :meth:`observation` returns only the :class:`Observation`.
    """

    def __init__(self, shard_dir: str | Path, split: str | None = None):
        self.shard_dir = Path(shard_dir)
        self.split = split
        self.shards = list_shards(shard_dir, split)
        self._index = [load_index(s.path) for s in self.shards]
        for s, idx in zip(self.shards, self._index):
            if len(idx) != s.num_scenes:
                raise ShardError(f"{s.path}: index has {len(idx)} scenes, manifest says {s.num_scenes}")
        self._rows = [(si, r) for si, idx in enumerate(self._index) for r in range(len(idx))]
        self.scene_ids = [sid for s in self.shards for sid in s.scene_ids]
        self._fds: dict[int, int] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self._rows)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_fds"] = {}
        return state

    def _fd(self, si: int) -> int:
        if os.getpid() != self._pid:  # forked: never reuse the parent's descriptors
            self._fds = {}
            self._pid = os.getpid()
        fd = self._fds.get(si)
        if fd is None:
            fd = os.open(self.shards[si].path, os.O_RDONLY)
            self._fds[si] = fd
        return fd

    def _payloads(self, i: int, members: Sequence[int]) -> list[bytes]:
        if not 0 <= i < len(self._rows):
            raise IndexError(f"scene index {i} out of range (0..{len(self._rows) - 1})")
        si, r = self._rows[i]
        fd = self._fd(si)
        out = []
        for m in members:
            off, size = self._index[si][r, m]
            data = os.pread(fd, int(size), int(off))
            if len(data) != size:
                raise ShardError(f"{self.shards[si].path}: truncated member {MEMBERS[m]} of scene {r}")
            out.append(data)
        return out

    def where(self, i: int) -> str:
        si, r = self._rows[i]
        return f"{self.shards[si].path}:{r}"

    def __getitem__(self, i: int) -> Scene:
        return decode_scene(self._payloads(i, range(len(MEMBERS))), where=self.where(i))

    def targets(self, i: int) -> tuple[Observation, np.ndarray, bytes]:
        """(observation, expert_future (8, 3), future_jpeg) without decoding the world arrays (training reads)."""
        p = self._payloads(i, range(len(MEMBERS)))
        where = self.where(i)
        arr = _load_npz(p[M_NPZ], where, _OBS_KEYS + ("expert_future",))  # one parse of the npz
        return _observation(arr, _load_meta(p[M_JSON], where), p), arr["expert_future"], p[M_FUTURE]

    def observation(self, i: int) -> Observation:
        return decode_observation(self._payloads(i, (M_NPZ, M_JSON, M_CAM0, M_CAM1)), where=self.where(i))

    def shard_of(self, i: int) -> tuple[int, int]:
        """(shard position, row within shard) of scene ``i``."""
        return self._rows[i]

    def close(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds = {}

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass
