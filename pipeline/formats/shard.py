"""Scene shards: WebDataset-layout tar files plus a sidecar offset index, and a random-access dataset.

Per scene ``<key>`` (see :func:`pipeline.scenes.scene_key`) a shard holds, in this order:

* ``<key>.npz``: zlib-compressed, fixed-shape arrays (agents padded to ``max_agents`` with masks; map ragged with
  offsets); no pickle;
* ``<key>.json``: ids, times, split, ego dimensions, format version;
* ``<key>.cam_f0_m05.jpg`` and ``<key>.cam_f0_t0.jpg``: the model's input frames (t0-0.5 s, t0), never re-encoded;
* ``<key>.cam_f0_p05.jpg``: the future frame (t0+0.5 s), a training target.

``<shard>.idx.npy`` is an int64 array (scenes, members, 3) of (offset, size, CRC-32) per member (columns
:class:`IndexCol`) for random access with ``os.pread``. Tars are written deterministically (fixed
mtime/uid/gid/mode), so identical scenes give identical bytes.

Nothing read is trusted; every failure is one :class:`ShardError` line naming the file, the scene (its id, or its
row when no ids are given) and the member:

* the index: its ``.npy`` header is checked before anything is allocated (little-endian int64, C order,
  ``(scenes, 5, 3)``, exactly the bytes that shape needs), every offset and size lies inside the tar, members sit
  exactly where :func:`write_shard` puts them (contiguous, in order) and only end-of-archive zeros follow the last
  one, so an index that drops, adds, swaps or moves an entry, and a tar cut short or extended, fail when the shard
  is opened;
* every member read: its 512-byte tar header equals, byte for byte, the header :func:`write_shard` writes for that
  name and size; its data matches the index CRC-32; its padding is zeros; the members of a row name one scene (the
  listed scene id when given); camera members are well-formed JPEGs (marker segments up to the scan and an
  end-of-image marker; no decoding, the CRC covers the scan data);
* decoded content: every npz array has the dtype and shape of ``docs/formats.md``, floats are finite and within
  :data:`MAX_ABS_VALUE` (1e7, the log reader's bound on map coordinates), ragged offsets run from 0 to the length
  they index, the driving command, agent types and map layers are known values, agent box sizes are in
  (0, 100] m; the json has every field with its type, all five ego dimensions in range, a ``scene_id`` that ends in
  its ``t0_ns`` and equals the tar member names, and ``num_agents`` equal to the npz's agent count.

So a damaged byte anywhere in a shard (member, header, padding, end of archive) or its index is an error, never
fewer scenes or a silently different scene.
"""
from __future__ import annotations

import dataclasses
import io
import json
import os
import re
import tarfile
import warnings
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
    AGENT_FRAMES,
    FUTURE_POSES,
    FUTURE_STEPS_10HZ,
    HISTORY_STEPS,
    MAP_LAYERS,
    OBJECT_TYPES,
    DrivingCommand,
    EgoCol,
    EgoSpec,
    EgoStatusCol,
    Observation,
    PlainScene,
    Scene,
    SceneAgentCol,
)

SHARD_FORMAT_VERSION: Final[int] = 2  # 2: the index carries a CRC-32 per member
MEMBERS: Final[tuple[str, ...]] = ("npz", "json", "cam_f0_m05.jpg", "cam_f0_t0.jpg", "cam_f0_p05.jpg")
M_NPZ, M_JSON, M_CAM0, M_CAM1, M_FUTURE = range(len(MEMBERS))
_JPEG_MEMBERS: Final[frozenset[int]] = frozenset({M_CAM0, M_CAM1, M_FUTURE})

_FLOAT32_WORLD = ("agent_states", "map_poly_xy", "centerline")

# Sanity bounds on what a scene may hold (see the module docstring).
MAX_ABS_VALUE: Final[float] = 1e7  # every float of a scene (metres, m/s, m/s², rad): the log reader's map bound
MAX_BOX_SIZE_M: Final[float] = 100.0  # agent length/width and ego dimensions (as the log reader)


class IndexCol(IntEnum):
    """Columns of a shard index entry."""

    OFFSET = 0  # byte offset of the member's data in the tar (its 512-byte header precedes it)
    SIZE = 1
    CRC32 = 2


class ShardError(ArtifactError):
    """A shard or index is malformed; the message names the file and scene (one line)."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split("\n")))


def _exc(e: BaseException) -> str:
    """An exception as one short line, for embedding in a :class:`ShardError`."""
    text = " ".join(f"{type(e).__name__}: {e}".split())
    return text if len(text) <= 300 else text[:297] + "..."


# ----------------------------------------------------------------------------------------------------------------
# Array and metadata checks

# key -> (dtype: an exact dtype string, or a kind letter "f"/"i"/"U"/"b"; shape, None = any length)
_NPZ_SPECS: Final[dict[str, tuple[str, tuple[int | None, ...]]]] = {
    "obs.ego_history": ("f4", (HISTORY_STEPS, len(EgoCol))),
    "obs.ego_status": ("f4", (len(EgoStatusCol),)),
    "obs.driving_command": ("i8", ()),
    "expert_future": ("f4", (FUTURE_POSES, 3)),
    "expert_future_10hz": ("f4", (FUTURE_STEPS_10HZ, 3)),
    "world_from_scene": ("f8", (3,)),
    "lane_center_xy": ("f", (None, 2)),
    "lane_center_offsets": ("i", (None,)),
    "lane_center_id": ("U", (None,)),
    "world.ego": ("f8", (7,)),
    "world.agent_tokens": ("U", (None,)),
    "world.agent_types": ("U", (None,)),
    "world.agent_states": ("f4", (AGENT_FRAMES, None, len(SceneAgentCol))),
    "world.agent_valid": ("b", (AGENT_FRAMES, None)),
    "world.map_poly_xy": ("f4", (None, 2)),
    "world.map_poly_offsets": ("i", (None,)),
    "world.map_poly_layer": ("U", (None,)),
    "world.map_poly_id": ("U", (None,)),
    "world.route_lane_ids": ("U", (None,)),
    "world.centerline": ("f4", (None, 3)),
    # optional (NAVSIM scenes): red on-route lane connectors per 0.1 s frame
    "world.red_light_ids": ("U", (None,)),
    "world.red_light_on": ("b", (AGENT_FRAMES, None)),
    "world.speed_limit_mps": ("f8", ()),  # optional: the starting lane's limit (NAVSIM scenes)
    # optional: PDM-Closed's trajectory planned by convert (float64: the labeler reuses it bit for bit)
    "world.reference_poses": ("f8", (None, 3)),
    "world.reference_key": ("U", ()),
}
_OPTIONAL_KEYS: Final[frozenset[str]] = frozenset({"world.red_light_ids", "world.red_light_on",
                                                   "world.speed_limit_mps", "world.reference_poses",
                                                   "world.reference_key"})


def _check_array(arr: np.ndarray, name: str, where: str) -> None:
    """Dtype and shape as :data:`_NPZ_SPECS` says; floats finite and within :data:`MAX_ABS_VALUE`."""
    want, shape = _NPZ_SPECS[name]
    ok_dtype = arr.dtype.kind == want if len(want) == 1 else arr.dtype == np.dtype(want)
    if not ok_dtype:
        raise ShardError(f"{where}: npz array '{name}' has dtype {arr.dtype}, expected {want}")
    if arr.ndim != len(shape) or any(w is not None and a != w for a, w in zip(arr.shape, shape)):
        want_s = "(" + ", ".join("N" if w is None else str(w) for w in shape) + ("," if len(shape) == 1 else "") + ")"
        raise ShardError(f"{where}: npz array '{name}' has shape {arr.shape}, expected {want_s}")
    if arr.dtype.kind == "f" and arr.size:
        if not np.all(np.isfinite(arr)):
            raise ShardError(f"{where}: npz array '{name}' holds NaN/inf")
        if np.max(np.abs(arr)) > MAX_ABS_VALUE:
            raise ShardError(f"{where}: npz array '{name}' holds {float(np.max(np.abs(arr))):g}, beyond the sane "
                             f"bound {MAX_ABS_VALUE:g}")


def _check_offsets(off: np.ndarray, n_items: int, n_values: int, name: str, where: str) -> None:
    if off.shape != (n_items + 1,) or off[0] != 0 or off[-1] != n_values or np.any(np.diff(off) < 0):
        raise ShardError(f"{where}: npz array '{name}' must run from 0 to {n_values} in {n_items + 1} non-decreasing "
                         f"steps, got {off.shape} {off[:3].tolist()}...")


def _check_world(arr: dict[str, np.ndarray], meta: dict[str, Any], where: str) -> None:
    """Ranges of the world arrays beyond what :meth:`PlainScene.from_arrays` checks (it runs after this)."""
    valid = arr["world.agent_valid"]
    states = arr["world.agent_states"]
    n = arr["world.agent_tokens"].shape[0]
    if states.shape[1] != n or valid.shape[1] != n or arr["world.agent_types"].shape != (n,):
        raise ShardError(f"{where}: npz agent arrays disagree on the number of agent slots (tokens {n}, types "
                         f"{arr['world.agent_types'].shape}, states {states.shape}, valid {valid.shape})")
    present = valid.any(axis=0)
    bad_type = present & ~np.isin(arr["world.agent_types"], OBJECT_TYPES)
    if bad_type.any():
        k = int(np.argmax(bad_type))
        raise ShardError(f"{where}: npz array 'world.agent_types' slot {k} is {str(arr['world.agent_types'][k])!r}, "
                         f"expected one of {list(OBJECT_TYPES)}")
    size = states[..., [SceneAgentCol.LENGTH, SceneAgentCol.WIDTH]][valid]
    if size.size and not (np.all(size > 0) and np.all(size <= MAX_BOX_SIZE_M)):
        raise ShardError(f"{where}: npz array 'world.agent_states' holds a box size outside (0, {MAX_BOX_SIZE_M:g}] m")
    if int(np.count_nonzero(present)) != meta["num_agents"]:
        raise ShardError(f"{where}: json num_agents is {meta['num_agents']}, the npz has "
                         f"{int(np.count_nonzero(present))} agents")
    layers = arr["world.map_poly_layer"]
    if layers.size and not np.all(np.isin(layers, MAP_LAYERS)):
        bad = next(str(x) for x in layers if str(x) not in MAP_LAYERS)
        raise ShardError(f"{where}: npz array 'world.map_poly_layer' holds {bad!r}, expected one of {list(MAP_LAYERS)}")
    if arr["world.map_poly_id"].shape != layers.shape:
        raise ShardError(f"{where}: npz arrays 'world.map_poly_id' {arr['world.map_poly_id'].shape} and "
                         f"'world.map_poly_layer' {layers.shape} differ in length")
    _check_offsets(arr["world.map_poly_offsets"], layers.shape[0], arr["world.map_poly_xy"].shape[0],
                   "world.map_poly_offsets", where)


def _check_jpeg(data: bytes) -> str | None:
    """Why ``data`` is not a well-formed JPEG, or None. Walks the marker segments up to the scan (a few hundred
    bytes, no decoding) and looks for the end-of-image marker after it; the CRC already covers the scan data."""
    n = len(data)
    if n < 4 or data[:3] != b"\xff\xd8\xff":
        return "does not start with a JPEG SOI marker"
    i, frame = 2, False
    while True:
        if i + 4 > n:
            return "ends before its scan (no SOS marker)"
        if data[i] != 0xFF:
            return f"no JPEG marker at byte {i}"
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0xD9) or 0xD0 <= marker <= 0xD7 or marker in (0x00, 0x01):
            return f"unexpected marker 0xFF{marker:02X} at byte {i}"
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if seg < 2 or i + 2 + seg > n:
            return f"segment 0xFF{marker:02X} at byte {i} overruns the data"
        if marker in _SOF_MARKERS:
            if seg < 8 or not int.from_bytes(data[i + 5:i + 7], "big") or not int.from_bytes(data[i + 7:i + 9], "big"):
                return f"frame header at byte {i} has a zero image size"
            frame = True
        i += 2 + seg
        if marker == 0xDA:
            break
    if not frame:
        return "has no frame header (SOF) before its scan"
    if data.rfind(b"\xff\xd9", i) < 0:
        return "has no end-of-image marker after its scan"
    return None


_SOF_MARKERS: Final[frozenset[int]] = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD,
                                                 0xCE, 0xCF})


def _world_arrays(world: PlainScene) -> dict[str, np.ndarray]:
    """The world's arrays as a shard stores them: float32 in the scene frame keeps ~1e-5 m resolution within the
    100 m map radius."""
    return {k: v.astype(np.float32) if k in _FLOAT32_WORLD else v for k, v in world.to_arrays().items()}


def stored_world(world: PlainScene) -> PlainScene:
    """The world exactly as a shard reader will return it (the float32 fields rounded as :func:`encode_scene` stores
    them): what per-scene work done before writing (``convert``'s PDM-Closed reference) must see."""
    return PlainScene.from_arrays(_world_arrays(world), source="<scene>")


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
    arrays.update({f"world.{k}": v for k, v in _world_arrays(scene.world).items()})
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
    if not scene.obs.scene_id.endswith(f"__{scene.obs.t0_ns}"):
        if TOKEN_ID.match(scene.obs.scene_id) is None:
            raise ValueError(f"scene id {scene.obs.scene_id!r} is neither <log>__<t0_ns> nor a token "
                             "(1-64 of A-Z a-z 0-9 _ -)")
        meta["scene_id_kind"] = "token"
    js = json.dumps(meta, sort_keys=True).encode()
    return [buf, js, scene.obs.camera_jpegs[0], scene.obs.camera_jpegs[1], scene.future_jpeg]


_OBS_KEYS: Final[tuple[str, ...]] = ("obs.ego_history", "obs.ego_status", "obs.driving_command")
_SCENE_KEYS: Final[tuple[str, ...]] = tuple(k for k in _NPZ_SPECS if k not in _OPTIONAL_KEYS)


def _load_npz(data: bytes, where: str, keys: Sequence[str]) -> dict[str, np.ndarray]:
    """The npz member's arrays ``keys`` (members are decompressed on access), each checked against
    :data:`_NPZ_SPECS`."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise ShardError(f"{where}: npz member lacks arrays {missing}")
            out = {k: z[k] for k in keys}
            if keys is _SCENE_KEYS:
                out.update({k: z[k] for k in _OPTIONAL_KEYS if k in z.files})
    except ShardError:
        raise
    except Exception as e:  # noqa: BLE001 - zip, zlib, numpy header or memory errors: report with the location
        raise ShardError(f"{where}: unreadable npz member ({_exc(e)})") from None
    for k in out:
        _check_array(out[k], k, where)
    return out


TOKEN_ID: Final[re.Pattern[str]] = re.compile(r"^[A-Za-z0-9_-]{1,64}$")  # token scene ids (NAVSIM)
_META_TYPES: Final[dict[str, type | tuple[type, ...]]] = {
    "scene_id": str, "log_id": str, "t0_ns": int, "split": str, "ego": dict, "num_agents": int}
_EGO_KEYS: Final[tuple[str, ...]] = tuple(f.name for f in dataclasses.fields(EgoSpec))


def _load_meta(data: bytes, where: str, key: str | None = None) -> dict[str, Any]:
    """The json member, checked: version, field types, ego dimensions in range, ``scene_id`` consistent with
    ``t0_ns`` and, when given, with the tar member ``key``."""
    try:
        meta = json.loads(data)
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise ShardError(f"{where}: unreadable json member ({_exc(e)})") from None
    if not isinstance(meta, dict):
        raise ShardError(f"{where}: json member is a {type(meta).__name__}, expected an object")
    if type(meta.get("format_version")) is not int or meta["format_version"] != SHARD_FORMAT_VERSION:
        raise ShardError(f"{where}: shard format version {meta.get('format_version')!r} != {SHARD_FORMAT_VERSION}")
    for k, tp in _META_TYPES.items():
        if not isinstance(meta.get(k), tp) or isinstance(meta.get(k), bool):
            raise ShardError(f"{where}: json member field '{k}' is {meta.get(k)!r}, expected {tp.__name__}")
    if meta["t0_ns"] < 0 or meta["num_agents"] < 0 or not meta["split"] or not meta["log_id"]:
        raise ShardError(f"{where}: json member fields t0_ns {meta['t0_ns']}, num_agents {meta['num_agents']}, "
                         f"split {meta['split']!r}, log_id {meta['log_id']!r} out of range")
    if meta.get("scene_id_kind", "log_t0") == "token":  # NAVSIM scenes keep their token as id
        id_ok = TOKEN_ID.match(meta["scene_id"]) is not None
    else:
        id_ok = meta["scene_id"].endswith(f"__{meta['t0_ns']}")
    if not id_ok or (key is not None and meta["scene_id"] != key):
        raise ShardError(f"{where}: json member field 'scene_id' {meta['scene_id']!r} does not match t0_ns "
                         f"{meta['t0_ns']}" + ("" if key is None else f" and the tar member name {key!r}"))
    ego = meta["ego"]
    if sorted(ego) != sorted(_EGO_KEYS):
        raise ShardError(f"{where}: json member field 'ego' has keys {sorted(ego)}, expected {sorted(_EGO_KEYS)}")
    for k in _EGO_KEYS:
        v = ego[k]
        lo = -MAX_BOX_SIZE_M if k == "rear_axle_to_center_m" else 0.0
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo < v <= MAX_BOX_SIZE_M:
            raise ShardError(f"{where}: json member field 'ego.{k}' is {v!r}, expected a number in "
                             f"({lo:g}, {MAX_BOX_SIZE_M:g}]")
    return meta


def _observation(arr: dict[str, np.ndarray], meta: dict[str, Any], payloads: Sequence[bytes], where: str
                 ) -> Observation:
    cmd = arr["obs.driving_command"]
    if int(cmd) not in {c.value for c in DrivingCommand}:
        raise ShardError(f"{where}: npz array 'obs.driving_command' is {int(cmd)}, expected one of "
                         f"{[c.value for c in DrivingCommand]}")
    return Observation(
        scene_id=meta["scene_id"], log_id=meta["log_id"], t0_ns=int(meta["t0_ns"]),
        camera_jpegs=(payloads[M_CAM0], payloads[M_CAM1]),
        ego_history=arr["obs.ego_history"], ego_status=arr["obs.ego_status"],
        driving_command=int(cmd),
    )


def decode_observation(payloads: Sequence[bytes], where: str = "<scene>", key: str | None = None) -> Observation:
    """Only the observation part: the npz, json and the two input frames (no future member is touched)."""
    arr = _load_npz(payloads[M_NPZ], where, _OBS_KEYS)
    return _observation(arr, _load_meta(payloads[M_JSON], where, key), payloads, where)


def decode_scene(payloads: Sequence[bytes], where: str = "<scene>", key: str | None = None) -> Scene:
    """Every member decoded and checked (dtypes, shapes, finite and bounded values, ranges, json fields); ``key``,
    when given, is the scene id the tar member names carry."""
    arr = _load_npz(payloads[M_NPZ], where, _SCENE_KEYS)
    meta = _load_meta(payloads[M_JSON], where, key)
    _check_offsets(arr["lane_center_offsets"], arr["lane_center_id"].shape[0], arr["lane_center_xy"].shape[0],
                   "lane_center_offsets", where)
    _check_world(arr, meta, where)
    try:
        world = PlainScene.from_arrays({k[6:]: v for k, v in arr.items() if k.startswith("world.")}, source=where)
    except Exception as e:  # noqa: BLE001 - any inconsistency of the world arrays is a damaged member
        raise ShardError(f"{where}: npz member: {_exc(e)}") from None
    return Scene(
        obs=_observation(arr, meta, payloads, where), expert_future=arr["expert_future"],
        expert_future_10hz=arr["expert_future_10hz"], future_jpeg=payloads[M_FUTURE], world=world,
        world_from_scene=arr["world_from_scene"], lane_center_xy=arr["lane_center_xy"],
        lane_center_offsets=arr["lane_center_offsets"], lane_center_id=arr["lane_center_id"],
        ego_spec=EgoSpec(**meta["ego"]), split=meta["split"],
    )


# ----------------------------------------------------------------------------------------------------------------
# Writing and the index


def _tar_header(name: str, size: int) -> tarfile.TarInfo:
    """The one tar header :func:`write_shard` writes for a member (the reader compares every header byte with it)."""
    info = tarfile.TarInfo(name)
    info.size = size
    info.mtime = 0
    info.mode = 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info


def _header_bytes(name: str, size: int) -> bytes:
    return _tar_header(name, size).tobuf(tarfile.USTAR_FORMAT, "utf-8", "surrogateescape")


def write_shard(path: str | Path, scenes: Sequence[Scene]) -> np.ndarray:
    """Write scenes to ``path`` (tar) and ``path.idx.npy`` atomically; returns the index array."""
    return _write_members(path, [(scene.obs.scene_id, encode_scene(scene)) for scene in scenes])


def _write_members(path: str | Path, rows: Sequence[tuple[str, Sequence[bytes]]], *, atomic: bool = True
                   ) -> np.ndarray:
    """The tar and index of ``rows`` = (scene key, payloads in :data:`MEMBERS` order); used by :func:`write_shard`
    and by tests that need a well-formed shard around chosen payloads (``atomic=False``: written in place, no
    fsync, for fuzzing)."""
    path = Path(path)
    index = np.zeros((len(rows), len(MEMBERS), len(IndexCol)), np.int64)

    def write_tar(target: Path) -> None:
        with tarfile.open(target, "w", format=tarfile.USTAR_FORMAT) as tar:
            for i, (key, payloads) in enumerate(rows):
                for m, (suffix, data) in enumerate(zip(MEMBERS, payloads, strict=True)):
                    tar.addfile(_tar_header(f"{key}.{suffix}", len(data)), io.BytesIO(data))
                    index[i, m] = (tar.offset - _padded(len(data)), len(data), zlib.crc32(data))

    if not atomic:
        write_tar(path)
        np.save(index_path(path), index, allow_pickle=False)
        return index
    with atomic_path(path) as tmp:
        write_tar(tmp)
    atomic_save_npy(index_path(path), index)
    return index


def _padded(n: int) -> int:
    return (n + tarfile.BLOCKSIZE - 1) // tarfile.BLOCKSIZE * tarfile.BLOCKSIZE


def index_path(shard: str | Path) -> Path:
    shard = Path(shard)
    return shard.with_name(shard.name + ".idx.npy")


_INDEX_DTYPE: Final = np.dtype("<i8")
_MAX_INDEX_BYTES: Final[int] = 1 << 30  # 9 million scenes; anything larger is a damaged header, not an index


def _read_index_file(p: Path, shard: Path) -> np.ndarray:
    """The ``.npy`` index, its header checked before any array is allocated: little-endian int64, C order,
    (scenes, members, columns) and exactly as many bytes as that shape needs (no more, no fewer)."""
    want = (len(MEMBERS), len(IndexCol))
    try:
        with open(p, "rb") as f:
            head = f.read(16 + 10000)
            total = os.fstat(f.fileno()).st_size
            fp = io.BytesIO(head)
            version = np.lib.format.read_magic(fp)
            if version not in ((1, 0), (2, 0), (3, 0)):
                raise ValueError(f"unsupported .npy version {version}")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # numpy warns about headers it has to repair; we refuse them anyway
                read_header = np.lib.format.read_array_header_1_0 if version[0] == 1 else \
                    np.lib.format.read_array_header_2_0
                shape, fortran, dtype = read_header(fp)
            start = fp.tell()
            if dtype != _INDEX_DTYPE or fortran or len(shape) != 3 or tuple(shape[1:]) != want:
                raise ShardError(f"{p}: index is {dtype}{' (Fortran order)' if fortran else ''} {shape}, expected "
                                 f"int64 (scenes, {want[0]}, {want[1]}) (shard format {SHARD_FORMAT_VERSION}; re-run "
                                 "convert for shards of an older format)")
            nbytes = int(np.prod(shape, dtype=np.int64)) * _INDEX_DTYPE.itemsize
            if nbytes > _MAX_INDEX_BYTES or start + nbytes != total:
                raise ShardError(f"{p}: index of shape {shape} needs {start + nbytes} bytes, the file has {total}")
            f.seek(start)
            data = f.read(nbytes)
    except FileNotFoundError:
        raise ShardError(f"{shard}: missing index {p.name}") from None
    except ShardError:
        raise
    except Exception as e:  # noqa: BLE001 - any unreadable index is named, not raised raw
        raise ShardError(f"{p}: unreadable index ({_exc(e)})") from None
    if len(data) != nbytes:
        raise ShardError(f"{p}: index shorter than its header says (read {len(data)} of {nbytes} bytes)")
    return np.frombuffer(data, _INDEX_DTYPE).reshape(shape).astype(np.int64)


def load_index(shard: str | Path, num_scenes: int | None = None) -> np.ndarray:
    """The shard's index, checked against the tar: header, dtype and shape (before loading), ``num_scenes`` rows
    when given (the count the manifest records), CRCs in range, and the members exactly where ``write_shard`` puts
    them: the first header at byte 0, each member's header right after the previous member's padded data, and after
    the last member only the tar's end-of-archive zeros. So a dropped, added, swapped or shifted entry, or a tar
    cut short or extended, is an error here, before any scene is read."""
    shard = Path(shard)
    p = index_path(shard)
    idx = _read_index_file(p, shard)
    if num_scenes is not None and len(idx) != num_scenes:
        raise ShardError(f"{p}: index has {len(idx)} scenes, the manifest says {num_scenes}")
    try:
        file_size = shard.stat().st_size
    except FileNotFoundError:
        raise ShardError(f"{shard}: shard file listed in the manifest is missing") from None
    except OSError as e:
        raise ShardError(f"{shard}: cannot stat the shard ({_exc(e)})") from None
    flat = idx.reshape(-1, len(IndexCol))
    off, size, crc = flat[:, IndexCol.OFFSET], flat[:, IndexCol.SIZE], flat[:, IndexCol.CRC32]

    def fail(r: int, why: str) -> ShardError:
        return ShardError(f"{p}: entry (scene {r // len(MEMBERS)}, member {MEMBERS[r % len(MEMBERS)]}) has offset "
                          f"{int(off[r])}, size {int(size[r])}, crc {int(crc[r])}: {why}")

    if flat.size:
        # Ranges first (every value within the file, so the sums below cannot overflow int64).
        bad = (off < tarfile.BLOCKSIZE) | (off > file_size) | (size < 0) | (size > file_size) | (crc < 0) \
            | (crc > 0xFFFFFFFF)
        bad |= ~bad & (off + size > file_size)
        if bad.any():
            raise fail(int(np.argmax(bad)), f"outside {shard.name} ({file_size} bytes) or out of order")
        expected = np.empty_like(off)
        expected[0] = tarfile.BLOCKSIZE
        padded = (off + size + tarfile.BLOCKSIZE - 1) // tarfile.BLOCKSIZE * tarfile.BLOCKSIZE
        expected[1:] = padded[:-1] + tarfile.BLOCKSIZE
        wrong = off != expected
        if wrong.any():
            r = int(np.argmax(wrong))
            raise fail(r, f"out of order: the tar puts it at {int(expected[r])} ("
                          + ("the first member)" if r == 0 else "right after the previous member)"))
        end = int(padded[-1])
    else:
        end = 0
    # tarfile ends an archive with two zero blocks, padded with zeros to a multiple of its record size
    want_size = -(-(end + 2 * tarfile.BLOCKSIZE) // tarfile.RECORDSIZE) * tarfile.RECORDSIZE
    tail = file_size - end
    if file_size != want_size:
        raise ShardError(f"{p}: the last member ends at byte {end}, so {shard.name} must have {want_size} bytes, it "
                         f"has {file_size} (members missing from the index, or the tar cut short or extended)")
    try:
        fd = os.open(shard, os.O_RDONLY)
        try:
            rest = os.pread(fd, tail, end)
        finally:
            os.close(fd)
    except OSError as e:
        raise ShardError(f"{shard}: cannot read ({_exc(e)})") from None
    if len(rest) != tail or rest.count(0) != tail:
        raise ShardError(f"{shard}: damaged end of archive after byte {end} (non-zero bytes where the tar ends; "
                         "members missing from the index?)")
    return idx


class ShardReader:
    """Reads scenes of one shard through its index with ``os.pread``; every byte read is checked: each member's
    tar header equals the one :func:`write_shard` writes for it (name, size, mode, times, owner, checksum), its
    data matches the CRC-32 the index recorded, its padding is zeros, the members of a row name one scene, and the
    camera members are well-formed JPEGs (markers only, no decoding).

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
            try:
                self._fd, self._pid = os.open(self.path, os.O_RDONLY), os.getpid()
            except OSError as e:
                raise ShardError(f"{self.path}: cannot open ({_exc(e)})") from None
        return self._fd

    def where(self, row: int) -> str:
        sid = self.scene_ids[row] if self.scene_ids is not None else f"row {row}"
        return f"{self.path}: scene {sid}"

    def read(self, row: int, members: Sequence[int] = tuple(range(len(MEMBERS)))) -> tuple[str, list[bytes]]:
        """(scene key from the tar headers, payloads of ``members``), every member checked."""
        if not 0 <= row < len(self.index):
            raise IndexError(f"{self.path}: scene row {row} out of range (0..{len(self.index) - 1})")
        fd = self._file()
        out = []
        key = self.scene_ids[row] if self.scene_ids is not None else None
        for m in members:
            off, size, crc = (int(v) for v in self.index[row, m])
            want = tarfile.BLOCKSIZE + _padded(size)
            try:
                raw = os.pread(fd, want, off - tarfile.BLOCKSIZE)
            except OSError as e:
                raise ShardError(f"{self.where(row)}: member {MEMBERS[m]} unreadable ({_exc(e)})") from None
            if len(raw) != want:
                raise ShardError(f"{self.where(row)}: member {MEMBERS[m]} truncated (file shorter than its index)")
            block = raw[:tarfile.BLOCKSIZE]
            name = f"{key}.{MEMBERS[m]}" if key is not None else None
            try:
                fast = name is not None and _header_bytes(name, size) == block
            except Exception:  # noqa: BLE001 - a listed scene id no tar header can hold: the slow path says so
                fast = False
            if not fast:  # parse the header to say what is wrong
                name = self._check_header(row, m, block, size, key)
                key = name.partition(".")[0]
            data = raw[tarfile.BLOCKSIZE:tarfile.BLOCKSIZE + size]
            if zlib.crc32(data) != crc:
                raise ShardError(f"{self.where(row)}: member {name} is corrupt (CRC-32 differs from the index)")
            if raw.count(0, tarfile.BLOCKSIZE + size) != want - tarfile.BLOCKSIZE - size:
                raise ShardError(f"{self.where(row)}: damaged tar padding after member {name}")
            if m in _JPEG_MEMBERS and (why := _check_jpeg(data)) is not None:
                raise ShardError(f"{self.where(row)}: member {name} is not a JPEG: it {why}")
            out.append(data)
        return key or "", out

    def _check_header(self, row: int, m: int, block: bytes, size: int, key: str | None) -> str:
        """The member name of a tar header ``block`` that must equal the canonical header of member ``m`` of the
        scene ``key`` (any scene when None) with ``size`` bytes; else a :class:`ShardError` saying why."""
        try:
            hdr = tarfile.TarInfo.frombuf(block, "utf-8", "surrogateescape")
        except Exception as e:  # noqa: BLE001 - TarError, or whatever a damaged field makes tarfile raise
            raise ShardError(f"{self.where(row)}: damaged tar header of member {MEMBERS[m]} ({_exc(e)})") from None
        name_key, _, suffix = hdr.name.partition(".")
        if suffix != MEMBERS[m] or hdr.size != size or not name_key or (key is not None and name_key != key):
            raise ShardError(f"{self.where(row)}: tar header says {hdr.name!r} ({hdr.size} bytes), the index "
                             f"expects member {MEMBERS[m]} of scene {key or '(any)'} ({size} bytes)")
        try:
            canonical = _header_bytes(hdr.name, size)
        except Exception as e:  # noqa: BLE001 - a name or field tarfile cannot write back
            raise ShardError(f"{self.where(row)}: damaged tar header of member {hdr.name!r} ({_exc(e)})") from None
        if canonical != block:
            at = next(i for i in range(tarfile.BLOCKSIZE) if canonical[i] != block[i])
            raise ShardError(f"{self.where(row)}: damaged tar header of member {hdr.name!r} (byte {at} differs "
                             "from the header write_shard writes)")
        return hdr.name

    def payloads(self, row: int, members: Sequence[int] = tuple(range(len(MEMBERS)))) -> list[bytes]:
        return self.read(row, members)[1]

    def scene(self, row: int) -> Scene:
        key, payloads = self.read(row)
        return decode_scene(payloads, where=self.where(row), key=key)

    def observation(self, row: int) -> Observation:
        key, payloads = self.read(row, (M_NPZ, M_JSON, M_CAM0, M_CAM1))
        return decode_observation(payloads, where=self.where(row), key=key)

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

    def _read(self, i: int, members: Sequence[int]) -> tuple[str, list[bytes]]:
        if not 0 <= i < len(self._rows):
            raise IndexError(f"scene index {i} out of range (0..{len(self._rows) - 1})")
        si, r = self._rows[i]
        return self._readers[si].read(r, members)

    def _payloads(self, i: int, members: Sequence[int]) -> list[bytes]:
        return self._read(i, members)[1]

    def where(self, i: int) -> str:
        si, r = self._rows[i]
        return self._readers[si].where(r)

    def __getitem__(self, i: int) -> Scene:
        key, p = self._read(i, range(len(MEMBERS)))
        return decode_scene(p, where=self.where(i), key=key)

    def targets(self, i: int) -> tuple[Observation, np.ndarray, bytes]:
        """(observation, expert_future (8, 3), future_jpeg) without decoding the world arrays (training reads)."""
        key, p = self._read(i, range(len(MEMBERS)))
        where = self.where(i)
        arr = _load_npz(p[M_NPZ], where, _OBS_KEYS + ("expert_future",))  # one parse of the npz
        return _observation(arr, _load_meta(p[M_JSON], where, key), p, where), arr["expert_future"], p[M_FUTURE]

    def observation(self, i: int) -> Observation:
        key, p = self._read(i, (M_NPZ, M_JSON, M_CAM0, M_CAM1))
        return decode_observation(p, where=self.where(i), key=key)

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
