"""Build-time checks of every sink's output path (docs/reliability.md, "refused").

Found before anything runs (exit 2, positioned at the sink's ``path``): an output that
is the graph file itself, the same file as another sink's output, an existing folder
(except a sink that writes a folder, a ROS 2 bag) or a device, pipe or socket. The
folder an output goes into is created here, so a run never fails on it after the work
is done; a folder that cannot be created is refused.

(A source's input as an output is refused by ``build._check_overwrites``.)
"""

from __future__ import annotations

import os
from pathlib import Path

from imupipe.errors import Diagnostic
from imupipe.outputs import is_special
from imupipe.pipeline.graph import GraphSpec
from imupipe.pipeline.plugin import Plugin, Sink


def _key(p: Path) -> tuple:
    """An identity for a path: (device, inode) when it exists, else its absolute form."""
    try:
        st = p.stat()
        return ("inode", st.st_dev, st.st_ino)
    except OSError:
        return ("path", os.path.normcase(os.path.abspath(p.resolve())))


def check_outputs(spec: GraphSpec, nodes: dict[str, Plugin], problems: list[Diagnostic]) -> None:
    """Append a positioned diagnostic for every output that must not be written."""
    graph_file = Path(spec.file)
    graph_key = _key(graph_file) if graph_file.is_file() else None
    claimed: dict[tuple, str] = {}
    for node_id, node in nodes.items():
        if not isinstance(node, Sink):
            continue
        n = spec.nodes[node_id]
        pos = n.where(("path",))
        label = f"{n.kind} '{node_id}'"
        paths = node.output_paths()
        for i, out in enumerate(paths):
            out = Path(out)
            key = _key(out)
            if graph_key is not None and key == graph_key:
                problems.append(
                    spec.diag(pos, f"{label}: refusing to overwrite the graph file {out}")
                )
                continue
            if key in claimed and claimed[key] != node_id:
                problems.append(
                    spec.diag(
                        pos,
                        f"{label}: {out} is also the output of sink '{claimed[key]}' "
                        "(one would overwrite the other)",
                    )
                )
                continue
            claimed.setdefault(key, node_id)
            if i:
                continue  # the files inside a folder output (a ROS 2 bag) it replaces
            what = is_special(out)
            if what == "a folder" and getattr(node, "folder_output", False):
                what = None
            if what is not None:
                problems.append(
                    spec.diag(pos, f"{label}: {out} is {what}; the output must be a file")
                )
                continue
            _make_folder(spec, out, pos, label, problems)


def _make_folder(spec: GraphSpec, out: Path, pos, label: str, problems: list[Diagnostic]) -> None:
    folder = out.parent
    if folder.is_dir():
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        reason = exc.strerror or str(exc)
        problems.append(spec.diag(pos, f"{label}: cannot create the folder {folder}: {reason}"))


__all__ = ["check_outputs"]
