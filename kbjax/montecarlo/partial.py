"""The finished chunks of a Monte Carlo run, kept in its output folder so it can be resumed.

While a run goes, its folder `OUT/partial/` holds

- `run.json`: what the run is (the caller's description: the reference's and the model's
  digests, seed, randomization, episodes, steps, controller, backend, chunk size, ...);
- `chunk-FFFFFF.npz`, one per finished chunk (`FFFFFF` the row of its first episode): the
  chunk's `BatchResult` arrays, `wall_s`, `compile_s`, everything its episodes drew (`index`,
  `x0`, `offset`, `param_NAME` per plant parameter, `noise_std`, `input_delay`, `dead_zone`,
  `seed`) and `run`, the digest of the run it belongs to (`run.json`'s description and, in a
  study, the run's subfolder), each written atomically (`io.save_npz`) when the chunk is done;
- for a study of several runs (`kbjax robustness`), one subfolder per run (`child`) with the
  chunks of that run, all under the one `run.json`.

Both are written from the first finished chunk on, so a run that stops earlier leaves nothing.
Resuming reads `run.json` and refuses a different run, naming the fields that differ, then
takes every chunk that passes `PartialRun.load`'s checks; a chunk that does not (unreadable,
wrong shapes or dtypes, a non-finite state, input or time, or one of another run: an episode
drawn otherwise, or another `run` digest) is named on stderr with what is wrong and recomputed.
The final outputs are written by the caller when every chunk is done, then `remove` deletes
what the run wrote there (and the folder, if nothing else is left in it). A symbolic link at
the folder (or a subfolder of a study's run) is refused: kbjax keeps its chunks in a folder of
its own.
"""

import contextlib
import hashlib
import json
import re
import sys
from pathlib import Path

import numpy as np

from ..errors import DataFileError, InvalidInputError
from ..io import load_npz, save_npz, strict_json, write_json
from .distributed import BatchResult
from .episodes import EpisodeTable

__all__ = ["RUN_FILE", "PartialRun"]

RUN_FILE = "run.json"
_CHUNK_NAME = re.compile(r"chunk-\d{6,}\.npz")
_COUNTERS = ("iterations", "failures", "inaccurate", "qp_iterations")


class PartialRun:
    """The chunks of one run (or of one run of a study: `child`) in `directory`.

    **Arguments:** `directory` (`OUT/partial`); `description`: a JSON-ready dict saying what the
    run is (compared field by field on `resume`); `resume`: take the chunks a previous,
    interrupted run of the same description left (a directory without `run.json` is a fresh
    start); otherwise a non-empty `directory` is refused, so an interrupted run is never
    overwritten by accident; `writer`: this process writes the files (process 0 of a
    multi-process run; the others only read them, and only on `resume`); `parent`: the
    `PartialRun` whose `run.json` covers this one (`child`).
    """

    def __init__(self, directory: str | Path, description: dict, resume: bool = False, writer: bool = True,
                 parent: "PartialRun | None" = None) -> None:
        self.directory = Path(directory)
        self.description = json.loads(strict_json(description))  # tuples as lists, as read back
        self.resume, self.writer = bool(resume), bool(writer)
        self.kept, self._parent, self._children = 0, parent, []
        self._started = self._verified = False
        if self.directory.is_symlink():
            raise InvalidInputError(f"{str(self.directory)!r} is a symbolic link: the chunks of a run are kept in a "
                                    "folder of its own; remove the link")
        part = None if parent is None else self.directory.name
        self._identity = hashlib.sha256(strict_json({"run": self.description, "part": part}).encode()).hexdigest()
        if parent is not None:
            self._verified = parent._verified
            parent._children.append(self)
            return
        run_file = self.directory / RUN_FILE
        if not (self.resume and run_file.is_file()):
            if writer and self.directory.is_dir() and any(self.directory.iterdir()):
                raise InvalidInputError(f"{str(self.directory)!r} holds an interrupted run: continue it with "
                                        "--resume, or remove that folder to start afresh")
            return
        try:
            theirs = json.loads(run_file.read_text())
        except (OSError, ValueError) as err:
            raise DataFileError(f"cannot resume: {str(run_file)!r} is not readable ({err})") from None
        if not isinstance(theirs, dict):
            raise DataFileError(f"cannot resume: {str(run_file)!r} is not a run description")
        differ = [k for k in sorted(set(theirs) | set(self.description)) if theirs.get(k) != self.description.get(k)]
        if differ:
            raise InvalidInputError(f"cannot resume: {str(self.directory)!r} is from another run: " + "; ".join(
                f"{k} {_short(theirs.get(k))} there, {_short(self.description.get(k))} now" for k in differ))
        self._started = self._verified = True

    def child(self, name: str) -> "PartialRun":
        """The `PartialRun` of one run of a study in the subfolder `name`, under this `run.json`."""
        return PartialRun(self.directory / name, self.description, self.resume, self.writer, parent=self)

    def episodes_kept(self) -> int:
        """The episodes in the chunks kept so far (loaded or written), children included."""
        return self.kept + sum(c.episodes_kept() for c in self._children)

    def chunk_path(self, first: int) -> Path:
        return self.directory / f"chunk-{first:06d}.npz"

    def load(self, first: int, table: EpisodeTable, steps: int, n_x: int, m: int) -> BatchResult | None:
        """The kept `BatchResult` of the chunk from row `first` whose episodes are `table`
        (`EpisodeTable` of the chunk's rows), `steps` samples of `n_x` states and `m` inputs;
        `None` if there is none (not resuming, or not written) or it fails a check (said on
        stderr: it is recomputed)."""
        path = self.chunk_path(first)
        if not (self._verified and path.is_file()):
            return None
        try:
            part = _read_chunk(path, self._identity, table, steps, n_x, m)
        except DataFileError as err:
            print(f"kbjax: {err}; recomputing that chunk", file=sys.stderr, flush=True)
            return None
        self.kept += len(table)
        return part

    def save(self, first: int, table: EpisodeTable, part: BatchResult) -> None:
        """Write the chunk from row `first` (episodes `table`, result `part`) atomically."""
        if not self.writer:
            return
        self._start()
        save_npz(self.chunk_path(first), run=np.array(self._identity), **_drawn(table),
                 wall_s=np.float64(part.wall_s), compile_s=np.float64(part.compile_s),
                 **{f: getattr(part, f) for f in BatchResult._fields[:-2]})
        self.kept += len(table)

    def _start(self):
        if self._parent is not None:
            self._parent._start()
        if not self._started:
            self.directory.mkdir(parents=True, exist_ok=True)
            if self._parent is None:
                write_json(self.directory / RUN_FILE, self.description, indent=2)
            self._started = True

    def remove(self) -> None:
        """Delete what the run wrote in the folder (all chunks done and the final outputs written):
        `run.json`, the chunk files and the children's folders; then the folder, unless something
        else is in it."""
        if not self.writer or self.directory.is_symlink() or not self.directory.is_dir():
            return
        for child in self._children:
            child.remove()
        ours = [self.directory / RUN_FILE] if self._parent is None else []
        ours += [p for p in self.directory.iterdir() if _CHUNK_NAME.fullmatch(p.name) and p.is_file()]
        for path in ours:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
        with contextlib.suppress(OSError):  # not empty: something there is not ours
            self.directory.rmdir()


def _short(value):
    text = strict_json(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _drawn(table):
    """What the episodes of `table` (an `EpisodeTable`) drew, as the chunk file's arrays."""
    return {"index": table.index, "x0": table.x0, "offset": table.offset,
            **{f"param_{k}": v for k, v in table.params.items()}, "noise_std": table.noise_std,
            "input_delay": np.int64(table.input_delay), "dead_zone": table.dead_zone, "seed": np.int64(table.seed)}


def _other_draw(data, table):
    """The first of `table`'s draws (`_drawn`) that the chunk's arrays `data` differ in, as
    "mu of episode 7 is 0.983 there, 0.901 in this run", or `None` if they agree."""
    for key, ours in _drawn(table).items():
        theirs = data[key]
        if np.array_equal(theirs, ours):
            continue
        what = key.removeprefix("param_")
        if key in ("noise_std", "input_delay", "dead_zone", "seed"):  # common to the episodes
            return f"{what} is {_short(theirs)} there, {_short(ours)} in this run"
        row = int(np.argwhere(theirs != ours)[0][0])
        return (f"{what} of episode {int(table.index[row])} is {_short(theirs[row])} there, "
                f"{_short(ours[row])} in this run")
    return None


def _read_chunk(path, identity, table, steps, n_x, m):
    """The chunk file's `BatchResult`; `DataFileError` saying what is wrong with it (`identity`:
    the digest of the run it must belong to)."""
    data = load_npz(path, "chunk")
    name = f"chunk {str(path)!r}"
    n = len(table)
    shapes = {"run": (), **{k: np.shape(v) for k, v in _drawn(table).items()}, "wall_s": (), "compile_s": (),
              "x": (n, steps + 1, n_x), "u": (n, steps, m), "u_plant": (n, steps, m), "cost": (n, steps),
              **dict.fromkeys(_COUNTERS, (n, steps))}
    for key, shape in shapes.items():
        if key not in data or data[key].shape != shape:
            got = data[key].shape if key in data else "missing"
            raise DataFileError(f"{name}: {key} should have shape {shape}, got {got}")
    floats = [k for k in shapes if k not in _COUNTERS + ("index", "input_delay", "seed", "run")]
    for keys, kinds, what in ((_COUNTERS + ("index", "input_delay", "seed"), "iu", "integers"),
                              (floats, "f", "floats")):
        for key in keys:
            if data[key].dtype.kind not in kinds:
                raise DataFileError(f"{name}: {key} should be {what}, got {data[key].dtype}")
    other = _other_draw(data, table)
    if other is not None:
        raise DataFileError(f"{name} holds other episodes than this run's rows there: {other}")
    if data["run"].dtype.kind != "U" or str(data["run"]) != identity:
        raise DataFileError(f"{name} is from another run (its run digest is not that of {RUN_FILE}'s run)")
    if not np.array_equal(data["x"][:, 0], table.x0):
        raise DataFileError(f"{name}: its trajectories do not start at its episodes' x0")
    for key in ("x", "u", "u_plant", "wall_s", "compile_s"):
        if not np.all(np.isfinite(data[key])):
            raise DataFileError(f"{name}: {key} is not finite")
    if data["wall_s"] < 0 or data["compile_s"] < 0:
        raise DataFileError(f"{name}: negative wall_s or compile_s")
    return BatchResult(*(data[f] for f in BatchResult._fields[:-2]), float(data["wall_s"]), float(data["compile_s"]))
