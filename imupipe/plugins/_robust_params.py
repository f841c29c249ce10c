"""The ``propagate`` stage's ``robust:`` block, derived from :class:`RobustParams`.

One source of truth: the pydantic model is generated from the dataclass's fields and
defaults, and each field's description from the dataclass's ``Attributes`` docstring,
so the graph reference and ``imupipe plugins show`` document what the kernel takes.
"""

from __future__ import annotations

import dataclasses
import re

from pydantic import Field as P
from pydantic import create_model

from imupipe.algorithm.robust import RobustParams
from imupipe.pipeline.params import Params

#: Kernel parameters set by the graph rather than the ``robust:`` block: the stage's own
#: ``max_gap_s``, and DCM0 from the upstream ``dcm_init`` stage.
_FROM_STAGE = ("max_gap_s", "init_samples")


def _attribute_docs(doc: str) -> dict[str, str]:
    out: dict[str, str] = {}
    names: list[str] = []
    for line in doc.split("Attributes", 1)[-1].splitlines()[2:]:
        if re.match(r"^    \S", line):
            names = [n.strip() for n in line.split(",")]
            for n in names:
                out[n] = ""
        elif line.strip() and names:
            for n in names:
                out[n] = (out[n] + " " + line.strip()).strip()
    return out


def _model() -> type[Params]:
    docs = _attribute_docs(RobustParams.__doc__ or "")
    fields = {}
    for f in dataclasses.fields(RobustParams):
        if f.name in _FROM_STAGE:
            continue
        fields[f.name] = (f.type, P(f.default, description=docs.get(f.name, "")))
    return create_model("RobustOptions", __base__=Params, **fields)


RobustOptions = _model()


def to_kernel(options: Params | None, *, max_gap_s: float) -> RobustParams:
    values = {} if options is None else options.model_dump()
    return RobustParams(**values, max_gap_s=max_gap_s)
