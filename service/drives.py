"""Durable drives: the online map of each drive on disk, one directory per drive.

A drive is a ``postprocess.drive_map.DriveMap`` (the tiled votes of the offline stitcher)
that grows one frame at a time. Its directory under ``--drives-dir``::

    <drive_id>/lock                 fcntl.flock: exclusive to write, shared to read
    <drive_id>/index.json           the committed version: format, version, frames, tiles
                                    and pieces (file version per tile), location, owner, times
    <drive_id>/frames.jsonl         one line per applied frame (token, pose, timestamp); only
                                    the first ``index.frames`` lines count
    <drive_id>/tiles/R_C.vN.npz     a tile's observed and votes (uint16) as of version N
    <drive_id>/pieces/R_C.vN.json   a tile's traced pieces as of version N (exact floats)
    <drive_id>/answers.bin          each applied frame's answer (the REST body its first send
                                    got) as zlib-compressed JSON (~4.5 KB a frame), one after
                                    the other; its frame's line says where (offset, length);
                                    only the first ``index.answers_bytes`` count
    <drive_id>/latest.vN.json       the frame applied last (version N): token, pose, its BEV
                                    patch and its elements in global metres (what a live
                                    viewer highlights)

Writing a frame (holding the exclusive lock): the changed tiles and pieces go to NEW files
named by the new version, the frame's line is appended, then ``index.json`` is replaced
atomically (a temporary file and ``os.replace``): that replace is the commit, and the
acknowledgement follows it. The files the old version named are removed after it. A
process killed at any point leaves the last committed version whole: files no index names
and lines past ``index.frames`` are dropped when the drive is next written. Readers take
the shared lock, so they see one whole version, never a mix. Power loss is not covered
(no fsync): a crash of the process, kill -9 included, is.

Several worker processes (``serve --workers N``) share the directory: each keeps the drives
it has read in memory and, under the lock, reloads only the tiles and pieces whose file
version the index says changed, and the frames past the ones it has.

Limits (``Settings``): open drives (429), frames per drive and tiles per drive (413); an
idle drive (no frame for ``drive_idle_s``) is deleted by the next request that sweeps. When
the service has a bearer token, a drive belongs to the token that created it (its sha256
is kept): another token gets 404, as for a drive that does not exist.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import secrets
import shutil
import threading
import time
import zlib
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from superfusion.postprocess.drive_map import DriveMap, FrameRecord, Key, Piece, footprint
from superfusion.postprocess.formats import rest_element, yaw_deg
from superfusion.runtime.errors import InputError, TooLargeError
from superfusion.runtime.files import write_atomic
from superfusion.runtime.geometry import ego_xy_to_global
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.types import MapPrediction

FORMAT = 1
_ID = re.compile(r"^[A-Za-z0-9_-]{8,64}$")


class DriveError(InputError):
    """A drive request the service refuses with ``status`` (404 unknown drive, 409 a frame
    outside the reorder window, 429 too many open drives), in the documented error body."""

    def __init__(self, status: int, field: str, expected: str, got: str | None = None):
        super().__init__(field, expected, got)
        self.status = status


def owner_of(token: str | None) -> str | None:
    """What a drive keeps of its creator's bearer token: its sha256 (None without auth)."""
    return None if not token else hashlib.sha256(token.encode()).hexdigest()


@dataclass
class DriveLimits:
    max_open: int = 64
    max_frames: int = 20_000
    max_tiles: int = 4096
    idle_s: float = 3600.0
    #: frames whose timestamp is more than this before the drive's newest are refused (409)
    reorder_window_s: float = 30.0
    #: tiles each process keeps in memory per drive (0.5 MB each; the rest are read from disk when needed)
    resident_tiles: int = 24
    #: drives each process keeps in memory (the least recently used others are read again when asked for)
    resident_drives: int = 16


def _key_name(key: Key) -> str:
    return f"{key[0]}_{key[1]}"


def _name_key(name: str) -> Key:
    r, c = name.split("_")
    return int(r), int(c)


class _Files:
    """The DriveMap's tile store: the tile files the current index names."""

    def __init__(self, root: Path):
        self.root = root
        self.tile_versions: dict[Key, int] = {}

    def load_tile(self, key: Key):
        v = self.tile_versions.get(key)
        if v is None:
            return None
        with np.load(self.root / "tiles" / f"{_key_name(key)}.v{v}.npz") as z:
            return z["observed"].copy(), z["votes"].copy()


@dataclass
class _Cached:
    m: DriveMap
    files: _Files
    index: dict
    piece_versions: dict
    #: token -> (offset, length) of its answer in answers.bin
    answers: dict = field(default_factory=dict)


class DriveStore:
    """The drives under ``root`` (made if missing); ``grid``: the model's BEV grid (each
    frame's footprint); ``map_params``: DriveMap's (resolution, min_share, ...)."""

    def __init__(self, root: str | Path, grid: BEVGrid, limits: DriveLimits | None = None, **map_params):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.grid, self.limits, self.map_params = grid, limits or DriveLimits(), map_params
        self._cache: OrderedDict[str, _Cached] = OrderedDict()
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()
        self._last_sweep = 0.0

    # --- directories and locks ---------------------------------------------------------
    def _dir(self, drive_id: str) -> Path:
        if not isinstance(drive_id, str) or not _ID.match(drive_id):
            raise DriveError(404, "drive_id", "the id POST /v1/drives returned", repr(drive_id)[:80])
        return self.root / drive_id

    def _thread_lock(self, drive_id: str) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault(drive_id, threading.Lock())

    @contextmanager
    def _locked(self, drive_id: str, exclusive: bool):
        """This process's lock of the drive, then the drive directory's flock (exclusive to
        write, shared to read); 404 when the drive is not there (or was deleted meanwhile)."""
        d = self._dir(drive_id)
        with self._thread_lock(drive_id):
            try:
                fd = os.open(d / "lock", os.O_RDWR)
            except FileNotFoundError:
                raise DriveError(404, "drive_id", "an open drive (POST /v1/drives)", drive_id) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
                if not (d / "index.json").is_file():  # deleted while this request waited
                    raise DriveError(404, "drive_id", "an open drive (POST /v1/drives)", drive_id)
                yield d
            finally:
                os.close(fd)  # (releases the flock)

    # --- drives ------------------------------------------------------------------------
    def create(self, location: str | None = None, owner: str | None = None) -> str:
        """A new, empty drive; its id. 429 when ``max_open`` drives are open."""
        self.sweep()
        open_now = sum(1 for p in self.root.iterdir() if p.is_dir() and (p / "index.json").is_file())
        if open_now >= self.limits.max_open:
            raise DriveError(429, "drives", f"at most {self.limits.max_open} open drives (DELETE one, or wait for "
                                            f"idle ones to expire after {self.limits.idle_s:g} s)", str(open_now))
        drive_id = secrets.token_urlsafe(16).replace("-", "A").replace("_", "B")
        tmp = self.root / f".new-{drive_id}"
        (tmp / "tiles").mkdir(parents=True)
        (tmp / "pieces").mkdir()
        (tmp / "lock").touch()
        (tmp / "frames.jsonl").touch()
        now = time.time()
        index = {"format": FORMAT, "drive_id": drive_id, "version": 0, "frames": 0, "frames_bytes": 0, "location": location,
                 "owner": owner, "created": now, "updated": now, "extent": None, "tiles": {}, "pieces": {},
                 "params": {k: v for k, v in self.map_params.items()}}
        write_atomic(tmp / "index.json", json.dumps(index).encode(), fsync=False)
        os.replace(tmp, self.root / drive_id)  # the drive appears whole
        return drive_id

    def check(self, drive_id: str, owner: str | None = None) -> dict:
        """404 unless the drive is open and ``owner``'s; its committed index (read with no
        lock: it is replaced whole, so this is one version, perhaps not the newest by the
        time the caller looks)."""
        try:
            index = self._index(self._dir(drive_id))
        except FileNotFoundError:
            raise DriveError(404, "drive_id", "an open drive (POST /v1/drives)", drive_id) from None
        self._check_owner(index, owner, drive_id)
        return index

    def open_drives(self, owner: str | None = None) -> list[dict]:
        """The open drives ``owner`` may see (its own, and those opened without a token),
        newest activity first: {drive_id, location, version, frames, extent, created, updated}."""
        out = []
        for p in self.root.iterdir():
            if not _ID.match(p.name):
                continue
            try:
                index = self._index(p)
            except (OSError, ValueError):
                continue  # not a drive, or deleted meanwhile
            if index.get("owner") is not None and index["owner"] != owner:
                continue
            out.append({k: index.get(k) for k in ("drive_id", "location", "version", "frames", "extent",
                                                   "created", "updated")})
        return sorted(out, key=lambda r: -float(r.get("updated") or 0.0))

    def latest(self, drive_id: str, index: dict) -> dict | None:
        """The frame ``index`` applied last (``latest.vN.json``), or None before the first
        frame; call it inside ``reading`` (the lock keeps the file from being replaced)."""
        v = index.get("latest")
        if v is None:
            return None
        try:
            return json.loads((self._dir(drive_id) / f"latest.v{v}.json").read_text())
        except (OSError, ValueError):
            return None

    def _index(self, d: Path) -> dict:
        return json.loads((d / "index.json").read_text())

    def _check_owner(self, index: dict, owner: str | None, drive_id: str) -> None:
        if index.get("owner") is not None and index["owner"] != owner:
            raise DriveError(404, "drive_id", "an open drive of this token", drive_id)

    def _sync(self, drive_id: str, d: Path, index: dict) -> _Cached:
        """This process's copy of the drive brought to ``index``'s version (the lock held)."""
        c = self._cache.get(drive_id)
        if c is not None:
            self._cache.move_to_end(drive_id)
        else:
            with self._guard:
                while len(self._cache) >= self.limits.resident_drives:
                    self._cache.popitem(last=False)  # (a request holding it keeps its own reference)
        if c is None or c.index.get("created") != index.get("created"):
            files = _Files(d)
            m = DriveMap(self.grid, max_tiles=self.limits.max_tiles, store=files,
                         max_resident_tiles=self.limits.resident_tiles, **self.map_params)
            c = self._cache[drive_id] = _Cached(m, files, {"frames": 0, "frames_bytes": 0, "tiles": {}, "pieces": {},
                                                           "version": -1, "created": index.get("created")}, {})
        if c.index["version"] == index["version"]:
            return c
        m = c.m
        new_tiles = {_name_key(k): v for k, v in index["tiles"].items()}
        for key, v in new_tiles.items():
            if c.files.tile_versions.get(key) != v:
                m.tiles.pop(key, None)  # read again from its new file when needed
        c.files.tile_versions = new_tiles
        m.known = set(new_tiles)
        for name, v in index["pieces"].items():
            if c.piece_versions.get(name) != v:
                key = _name_key(name)
                doc = json.loads((d / "pieces" / f"{name}.v{v}.json").read_text())
                m.mask_hash[key] = doc["hash"]
                ps = [Piece(p["cls"], np.array(p["points"], np.float64).reshape(-1, 2),
                            (None if p["ends"][0] is None else tuple(p["ends"][0]),
                             None if p["ends"][1] is None else tuple(p["ends"][1])),  # type: ignore[arg-type]
                            p["share_sum"], p["share_n"]) for p in doc["pieces"]]
                if ps:
                    m.pieces[key] = ps
                else:
                    m.pieces.pop(key, None)
                c.piece_versions[name] = v
        if index["frames"] > len(m.frames):
            with open(d / "frames.jsonl", "rb") as f:  # only the lines this process has not read
                f.seek(c.index.get("frames_bytes", 0))
                data = f.read(index["frames_bytes"] - c.index.get("frames_bytes", 0))
            for line in data.split(b"\n")[:index["frames"] - len(m.frames)]:
                r = json.loads(line)
                if r.get("answer"):
                    c.answers[r["token"]] = (int(r["answer"][0]), int(r["answer"][1]))
                m.frames.append(FrameRecord(r["token"], np.array(r["pose"], np.float64).reshape(4, 4), r["timestamp"]))
                m.tokens.add(r["token"])
        m.extent = None if index["extent"] is None else np.array(index["extent"], np.float64)
        m.version = index["version"]
        m.stale.clear()
        c.index = index
        return c

    def _drop_uncommitted(self, d: Path, index: dict) -> None:
        """What a killed writer left: files no index names, frame lines past index.frames."""
        named = {f"{k}.v{v}.npz" for k, v in index["tiles"].items()} | {f"{k}.v{v}.json" for k, v in index["pieces"].items()}
        for sub in ("tiles", "pieces"):
            for p in (d / sub).iterdir():
                if p.name not in named:
                    p.unlink(missing_ok=True)
        for p in d.glob("latest.v*.json"):
            if p.name != f"latest.v{index.get('latest')}.json":
                p.unlink(missing_ok=True)
        with open(d / "frames.jsonl", "rb+") as f:
            data = f.read()
            keep = data[:index["frames_bytes"]]
            if keep != data:
                f.seek(0)
                f.write(keep)
                f.truncate()
        answers = d / "answers.bin"
        if answers.exists() and answers.stat().st_size > index.get("answers_bytes", 0):
            os.truncate(answers, index.get("answers_bytes", 0))

    def add_frame(self, drive_id: str, pred: MapPrediction, timestamp: float | None = None,
                  owner: str | None = None, answer: dict | None = None) -> dict:
        """Apply one frame (its elements in ego metres, ``ego_pose`` set) once per token and
        commit, with ``answer`` (the REST body sent back for it, kept for ``answer``);
        returns {"applied", "version", "frames", "extent"}. A token applied before changes
        nothing ("applied": false)."""
        if not pred.token:
            raise InputError("calibration.token", "a non-empty frame token (a drive applies each token once)", "''")
        if pred.ego_pose is None:
            raise InputError("calibration.ego_pose", "the frame's ego -> global pose (a drive places frames by it)")
        with self._locked(drive_id, exclusive=True) as d:
            index = self._index(d)
            self._check_owner(index, owner, drive_id)
            c = self._sync(drive_id, d, index)
            m = c.m
            if pred.token in m.tokens:
                return self._summary(drive_id, c, applied=False)
            if index["frames"] >= self.limits.max_frames:
                raise TooLargeError("frames", f"at most {self.limits.max_frames} frames per drive", str(index["frames"] + 1))
            stamps = [f.timestamp for f in m.frames if f.timestamp is not None]
            if timestamp is not None and stamps and timestamp < max(stamps) - self.limits.reorder_window_s * 1e6:
                raise DriveError(409, "timestamp", f"a frame at most {self.limits.reorder_window_s:g} s older than the "
                                                   f"drive's newest ({max(stamps)} us)", str(timestamp))
            if (d / "pending").exists():  # a writer was killed before its commit
                self._drop_uncommitted(d, index)
            try:
                m.add(pred, timestamp)
                m.refresh()
            except Exception:
                self._cache.pop(drive_id, None)  # the copy in memory is ahead of the disk: read it again
                raise
            self._commit(d, c, pred, timestamp, answer)
            return self._summary(drive_id, c, applied=True)

    def answer(self, drive_id: str, token: str, owner: str | None = None) -> tuple[dict, dict] | None:
        """What the first send of frame ``token`` was answered (its REST body) and the
        drive's summary now ("applied": false), or None when the drive has not applied that
        token (or applied it without keeping its answer: drives written before answers were
        kept). A frame sent again is answered from here, without running the network."""
        with self._locked(drive_id, exclusive=False) as d:
            index = self._index(d)
            self._check_owner(index, owner, drive_id)
            c = self._sync(drive_id, d, index)
            where = c.answers.get(token)
            if where is None:
                return None
            with open(d / "answers.bin", "rb") as f:
                f.seek(where[0])
                body = json.loads(zlib.decompress(f.read(where[1])))
            return body, self._summary(drive_id, c, applied=False)

    def _commit(self, d: Path, c: _Cached, pred: MapPrediction, timestamp: float | None,
                answer: dict | None = None) -> None:
        m = c.m
        v = m.version
        tiles, pieces = m.take_changes()
        (d / "pending").touch()
        index = dict(c.index)
        old = []
        new_tiles = dict(index["tiles"])
        for key in sorted(tiles):
            o, votes = m.tiles[key]
            buf = _npz_bytes(observed=o, votes=votes)
            write_atomic(d / "tiles" / f"{_key_name(key)}.v{v}.npz", buf, fsync=False)
            name = _key_name(key)
            if name in new_tiles:
                old.append(d / "tiles" / f"{name}.v{new_tiles[name]}.npz")
            new_tiles[name] = v
            c.files.tile_versions[key] = v
        new_pieces = dict(index["pieces"])
        for key in sorted(pieces):
            name = _key_name(key)
            doc = {"hash": m.mask_hash.get(key), "pieces": [
                {"cls": p.cls, "points": p.points.tolist(), "ends": [None if e is None else list(e) for e in p.ends],
                 "share_sum": p.share_sum, "share_n": p.share_n} for p in m.pieces.get(key, [])]}
            write_atomic(d / "pieces" / f"{name}.v{v}.json", json.dumps(doc).encode(), fsync=False)
            if name in new_pieces:
                old.append(d / "pieces" / f"{name}.v{new_pieces[name]}.json")
            new_pieces[name] = v
            c.piece_versions[name] = v
        T = np.asarray(pred.ego_pose, float)
        latest = {"token": pred.token, "timestamp": timestamp, "version": v,
                  "x": round(float(T[0, 3]), 3), "y": round(float(T[1, 3]), 3),
                  "yaw_deg": yaw_deg(T), "footprint": np.round(footprint(T, self.grid), 3).tolist(),
                  "elements": [rest_element(e, ego_xy_to_global(T, e.points)) for e in pred.elements]}
        write_atomic(d / f"latest.v{v}.json", json.dumps(latest).encode(), fsync=False)
        if index.get("latest") is not None:
            old.append(d / f"latest.v{index['latest']}.json")
        rec = {"token": pred.token, "pose": np.asarray(pred.ego_pose, float).ravel().tolist(), "timestamp": timestamp}
        answers_bytes = index.get("answers_bytes", 0)
        if answer is not None:
            data = zlib.compress(json.dumps(answer).encode(), 1)
            fd = os.open(d / "answers.bin", os.O_RDWR | os.O_CREAT, 0o644)
            try:
                os.ftruncate(fd, answers_bytes)  # (what a killed writer appended is not committed)
                os.pwrite(fd, data, answers_bytes)
            finally:
                os.close(fd)
            rec["answer"] = [answers_bytes, len(data)]
            c.answers[pred.token] = (answers_bytes, len(data))
            answers_bytes += len(data)
        line = json.dumps(rec).encode() + b"\n"
        with open(d / "frames.jsonl", "r+b") as f:
            f.seek(index["frames_bytes"])
            f.truncate()
            f.write(line)
        index.update(version=v, frames=len(m.frames), frames_bytes=index["frames_bytes"] + len(line),
                     answers_bytes=answers_bytes, updated=time.time(), tiles=new_tiles, pieces=new_pieces, latest=v,
                     extent=None if m.extent is None else m.extent.tolist())
        write_atomic(d / "index.json", json.dumps(index).encode(), fsync=False)  # the commit
        c.index = index
        for p in old:
            p.unlink(missing_ok=True)
        (d / "pending").unlink(missing_ok=True)
        m.evict()

    def _summary(self, drive_id: str, c: _Cached, applied: bool) -> dict:
        ext = c.index.get("extent")
        return {"drive_id": drive_id, "applied": applied, "version": c.index["version"], "frames": c.index["frames"],
                "extent": None if ext is None else [round(float(x), 3) for x in ext]}

    @contextmanager
    def reading(self, drive_id: str, owner: str | None = None):
        """The drive's map at one whole version (the shared lock held meanwhile):
        yields (DriveMap, index)."""
        with self._locked(drive_id, exclusive=False) as d:
            index = self._index(d)
            self._check_owner(index, owner, drive_id)
            c = self._sync(drive_id, d, index)
            yield c.m, c.index
            c.m.evict()

    def delete(self, drive_id: str, owner: str | None = None) -> None:
        with self._locked(drive_id, exclusive=True) as d:
            self._check_owner(self._index(d), owner, drive_id)
            self._remove(drive_id, d)

    def _remove(self, drive_id: str, d: Path) -> None:
        (d / "index.json").unlink()  # first: waiting requests see the drive gone
        gone = self.root / f".gone-{drive_id}-{os.getpid()}"
        os.replace(d, gone)
        shutil.rmtree(gone, ignore_errors=True)
        self._cache.pop(drive_id, None)

    def sweep(self, every_s: float = 10.0) -> list[str]:
        """Delete the drives idle for ``limits.idle_s`` (at most once per ``every_s``); and
        what a killed create or delete left. Returns the ids removed."""
        now = time.time()
        if now - self._last_sweep < every_s:
            return []
        self._last_sweep = now
        gone = []
        for p in self.root.iterdir():
            if p.name.startswith((".new-", ".gone-")) and now - p.stat().st_mtime > 60:
                shutil.rmtree(p, ignore_errors=True)
                continue
            if not p.is_dir() or not _ID.match(p.name):
                continue
            try:
                index = self._index(p)
            except (OSError, ValueError):
                continue
            if now - float(index.get("updated", now)) <= self.limits.idle_s:
                continue
            try:
                fd = os.open(p / "lock", os.O_RDWR)
            except FileNotFoundError:
                continue
            try:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    continue  # in use right now: not idle
                if (p / "index.json").is_file() and now - float(self._index(p).get("updated", now)) > self.limits.idle_s:
                    self._remove(p.name, p)
                    gone.append(p.name)
            finally:
                os.close(fd)
        return gone


def _npz_bytes(**arrays) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()
