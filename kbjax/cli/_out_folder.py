"""The output folder of a command that writes named files into a folder the user names (`--out`).

For the whole run the folder is locked: an exclusive `fcntl.flock` on `.kbjax.lock` inside it
(created with the folder if that is missing), so a second command on the same folder is
refused at once with one line, instead of the two mixing or replacing each other's files. The
lock file is removed when the run ends, and the folder too if the command created it and left
nothing in it.

A file is replaced only if this command wrote it: the folder's `.kbjax-outputs.json` lists each
file a command wrote there, `{"files": {NAME: {"command": COMMAND, "sha256": DIGEST}}}`
(`sha256` is `null` while the command writes it). A file this command is about to write that is
there but not listed for it, listed for another command, changed since (another digest), or
not a regular file (a symbolic link, a folder) is refused, naming it, before the command starts
its work, and again just before it writes.
"""

import contextlib
import fcntl
import json
import os
from collections.abc import Iterable
from pathlib import Path

from ..errors import InvalidInputError
from ..io import check_output_dir, file_digest, write_json

__all__ = ["LOCK_FILE", "MANIFEST_FILE", "OutputFolder"]

LOCK_FILE = ".kbjax.lock"
MANIFEST_FILE = ".kbjax-outputs.json"


class OutputFolder:
    """The folder `path` that `command` (its name, e.g. `"montecarlo"`) writes the files `names`
    into (module docstring); a context manager holding the folder's lock."""

    def __init__(self, path: str | os.PathLike, command: str, names: Iterable[str]) -> None:
        self.path, self.command, self.names = Path(path), command, tuple(names)
        self._fd: int | None = None
        self._created = False

    def __enter__(self) -> "OutputFolder":
        check_output_dir(self.path)
        if not self.path.is_dir():
            self.path.mkdir(parents=True)
            self._created = True
        try:
            self._lock()
            self.check()
        except BaseException:
            self._release()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self._release()

    def check(self) -> None:
        """Refuse (`InvalidInputError`, naming the file) to replace a file of `names` this command did not write."""
        files = self._manifest()
        for name in self.names:
            path = self.path / name
            if not os.path.lexists(path):
                continue
            entry = files.get(name)
            if path.is_symlink() or not path.is_file():
                why = "is a symbolic link" if path.is_symlink() else "is not a regular file"
            elif not isinstance(entry, dict) or entry.get("command") != self.command:
                why = f"was not written by kbjax {self.command}"
            elif entry.get("sha256") not in (None, file_digest(path)):
                why = f"was changed since kbjax {self.command} wrote it"
            else:
                continue
            raise InvalidInputError(f"{str(path)!r} {why}; it is not replaced (move it away or choose another --out)")

    def writing(self) -> None:
        """Check again (`check`), then list `names` as being written by this command: call it just before writing."""
        self.check()
        self._write_manifest(dict.fromkeys(self.names))

    def written(self) -> None:
        """List the files of `names` now in the folder with their digests: call it once they are written."""
        self._write_manifest({name: file_digest(self.path / name) for name in self.names
                              if (self.path / name).is_file()})

    def _manifest(self) -> dict:
        try:
            files = json.loads((self.path / MANIFEST_FILE).read_text()).get("files")
        except (OSError, ValueError, AttributeError):  # none, or not ours: nothing is listed
            return {}
        return files if isinstance(files, dict) else {}

    def _write_manifest(self, digests: dict) -> None:
        files = {name: entry for name, entry in self._manifest().items() if name not in self.names}
        files.update({name: {"command": self.command, "sha256": digest} for name, digest in digests.items()})
        write_json(self.path / MANIFEST_FILE, {"files": dict(sorted(files.items()))}, indent=1)

    def _lock(self) -> None:
        """Take the folder's lock, or refuse naming the process that holds it. A lock file removed
        by its holder between our open and our lock is another file than the one now there:
        then try again."""
        lock = self.path / LOCK_FILE
        for _ in range(100):
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 32).decode(errors="replace").strip()
                os.close(fd)
                by = f" (process {holder})" if holder.isdigit() else ""
                raise InvalidInputError(f"output directory {str(self.path)!r} is in use by another kbjax "
                                        f"command{by}; wait for it to finish or choose another --out") from None
            try:
                same = os.stat(lock).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
                self._fd = fd
                return
            os.close(fd)
        raise InvalidInputError(f"output directory {str(self.path)!r}: cannot take its lock {LOCK_FILE}")

    def _release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(FileNotFoundError):
                (self.path / LOCK_FILE).unlink()
            os.close(self._fd)
            self._fd = None
        if self._created:
            with contextlib.suppress(OSError):  # not empty: the command wrote something
                self.path.rmdir()

