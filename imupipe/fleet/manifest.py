"""The manifest of a ``--each`` run: ``OUT_DIR/imupipe-manifest.jsonl``, one JSON line
per input, and what ``--skip-existing`` decides from it.

A line::

    {"input": "s3://b/flights/a.mcap", "status": "ok", "rows": 901234,
     "outputs": ["s3://b/out/a.csv"], "output_sizes": [81234567], "error": null,
     "input_size": 5123456, "input_version": "9b2cf535f27731c974343645a3985328",
     "graph_hash": "sha256:...", "imupipe": "0.1.0",
     "seconds": 3.1, "finished": "2026-12-17T05:01:02+00:00", "worker": "tcp://10.0.0.7:40123"}

Lines are appended as inputs finish (a killed run keeps what it finished; a line cut
short by the kill is ignored), and at the end of every run the file is rewritten, one
line per input in input order, the newest entry of each (so an interrupted run that is
resumed ends with the same manifest as one that was not, but for ``seconds``,
``finished`` and ``worker``). ``input_version`` is the store's etag where it gives one,
else the modification time (ns for a local file).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from imupipe.fleet import locations
from imupipe.fleet.locations import Found

NAME = "imupipe-manifest.jsonl"
#: fields that differ between two runs doing the same work
VOLATILE = ("seconds", "finished", "worker")
log = logging.getLogger("imupipe.fleet")


def graph_hash(graph: str | Path, overrides: Sequence[str], batch_size: int | None) -> str:
    """What decides the outputs besides the input: the graph file's bytes, the ``--set``
    overrides, and imupipe's version (batch_size is included although outputs do not
    depend on it, so that a changed command line is never taken for the same run)."""
    import imupipe

    h = hashlib.sha256(Path(graph).read_bytes())
    h.update(json.dumps([list(overrides), batch_size, imupipe.__version__]).encode())
    return "sha256:" + h.hexdigest()


class Manifest:
    """The manifest file in an output folder (local or a URL)."""

    def __init__(self, out_dir: str) -> None:
        self.url = locations.join(out_dir, NAME)
        self.remote = locations.is_remote(self.url)
        self.entries: dict[str, dict[str, Any]] = {}
        self._last_flush = 0.0
        self._dirty = False

    def load(self) -> dict[str, dict[str, Any]]:
        """The newest entry of each input (none if there is no manifest yet)."""
        text = self._read()
        for n, line in enumerate(text.splitlines(), 1):
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
                self.entries[entry["input"]] = entry
            except (ValueError, KeyError, TypeError):
                log.warning("%s:%d: not a manifest entry (a line cut by a kill?), ignored",
                            self.url, n)  # fmt: skip
        return self.entries

    def _read(self) -> str:
        if self.remote:
            fs, path = locations.filesystem(self.url)
            fs.invalidate_cache()
            if not fs.exists(path):
                return ""
            with fs.open(path, "rb") as f:
                return f.read().decode("utf-8", "replace")
        p = Path(self.url)
        return p.read_text(encoding="utf-8", errors="replace") if p.is_file() else ""

    def record(self, entry: dict[str, Any]) -> None:
        """Add one input's entry: appended to a local file at once; a remote manifest
        (objects cannot be appended to) is rewritten at most every 5 s and at the end."""
        self.entries[entry["input"]] = entry
        if not self.remote:
            with open(self.url, "a", encoding="utf-8") as f:
                f.write(json.dumps(entry) + "\n")
            return
        self._dirty = True
        if time.monotonic() - self._last_flush > 5.0:
            self.rewrite([])

    def rewrite(self, order: Sequence[str]) -> None:
        """Write every entry, the inputs of ``order`` first in that order, atomically
        (temporary file then rename; on a remote store via :func:`locations.publish`)."""
        rank = {u: i for i, u in enumerate(order)}
        keys = sorted(self.entries, key=lambda u: (rank.get(u, len(rank)), u))
        text = "".join(json.dumps(self.entries[k]) + "\n" for k in keys)
        if self.remote:
            import tempfile

            with tempfile.TemporaryDirectory(prefix="imupipe-manifest-") as tmp:
                local = os.path.join(tmp, NAME)
                Path(local).write_text(text, encoding="utf-8")
                locations.publish(local, self.url)
            self._last_flush = time.monotonic()
            self._dirty = False
            return
        temp = f"{self.url}.{os.getpid()}.part"
        Path(temp).write_text(text, encoding="utf-8")
        os.replace(temp, self.url)


def entry_for(result: dict[str, Any], found: Found, ghash: str) -> dict[str, Any]:
    import imupipe

    return {
        "input": result["input"],
        "status": "ok" if result["ok"] else "failed",
        "rows": result["samples"],
        "outputs": result["outputs"] if result["ok"] else [],
        "output_sizes": result.get("output_sizes", []),
        "error": result["error"],
        "input_size": found.size,
        "input_version": found.version,
        "graph_hash": ghash,
        "imupipe": imupipe.__version__,
        "seconds": round(result["seconds"], 3),
        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
        "worker": result.get("worker"),
    }


def is_done(entry: dict[str, Any] | None, found: Found, ghash: str, outputs: Sequence[str]) -> bool:
    """Whether ``--skip-existing`` may skip this input: it succeeded, from the same
    input (size and etag or mtime) and the same graph, and every output is there with
    the size it had then."""
    if not entry or entry.get("status") != "ok":
        return False
    if (entry.get("input_size"), entry.get("input_version"), entry.get("graph_hash")) != (
        found.size, found.version, ghash,
    ):  # fmt: skip
        return False
    if sorted(entry.get("outputs", [])) != sorted(outputs):
        return False
    sizes = dict(zip(entry.get("outputs", []), entry.get("output_sizes", []), strict=False))
    try:
        return all(locations.size_of(o) == sizes.get(o) is not None for o in outputs)
    except OSError:
        return False


def comparable(entry: dict[str, Any]) -> dict[str, Any]:
    """An entry without the fields that differ between two runs doing the same work."""
    return {k: v for k, v in entry.items() if k not in VOLATILE}
