"""What the ``mcap`` and ``rosbag`` plugins share.

Sources: the read plan (which topics make the stream, decided at build time from the
log's inventory) and the merger that joins the topics into rows; a subclass says how
to take the inventory and how to feed the messages. Sinks: the topic plan and the
write loop, through a writer with the same interface (``write_fields``, ``close``,
``abort``); a subclass only says how to open its writer.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from imupipe import outputs
from imupipe.errors import SchemaMismatch
from imupipe.formats import transforms as tf
from imupipe.logs import streams as ls
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.plugin import Sink, Source
from imupipe.pipeline.schema import Schema


class LogSource(Source):
    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.path = Path(params.path)
        self.plan: ls.ReadPlan | None = None
        self.inventory: ls.LogInventory | None = None
        self._merger: ls.StreamMerger | None = None

    @abstractmethod
    def read_inventory(self) -> ls.LogInventory:
        """What the log holds (topics, types, counts), without reading every message."""

    def _plan(self) -> ls.ReadPlan:
        if self.plan is None:
            self.inventory = self.read_inventory()
            plan = ls.plan_read(self.inventory, self.params)
            extras = ls.message_extras(self.inventory, plan)
            if extras:  # frame_id and covariances, for a log sink downstream
                plan.schema = plan.schema.with_metadata(**{ls.META_MESSAGES: extras})
            self.plan = plan
        return self.plan

    def schema(self) -> Schema:
        return self._plan().schema

    def total_hint(self) -> int | None:
        plan = self._plan()
        assert self.inventory is not None
        return self.inventory.topics[plan.primary.topic].count

    def new_merger(self, batch_size: int) -> ls.StreamMerger:
        p = self.params
        self._merger = ls.StreamMerger(
            self._plan(),
            batch_size=batch_size,
            join=p.join,
            max_age_s=p.max_age,
            reorder_window_s=p.reorder_window,
            logger=self.ctx.log,
            time=p.time,
            strict=p.strict,
        )
        return self._merger

    def stats(self) -> dict[str, Any]:
        return self._merger.stats() if self._merger is not None else {}


class LogSink(Sink):
    max_inputs = 1

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.path = Path(params.path)
        self.plan: ls.WritePlan | None = None
        self._w: Any = None
        self.rows = 0

    def output_paths(self) -> list[Path]:
        return [self.path]

    def accept(self, schemas: Mapping[str, Schema]) -> None:
        (schema,) = schemas.values()
        self.plan = ls.plan_write(schema, self.params.fields, self.ctx.log)
        self.schemas = dict(schemas)
        for name in self.params.covariances:
            if not any(name in names for names in ls.rc.COVARIANCES.values()):
                from imupipe.pipeline.build import ParamError

                known = ", ".join(n for ns in ls.rc.COVARIANCES.values() for n in ns)
                raise ParamError("covariances", f"covariances: {name!r} is not one of {known}")
        self.extras = ls.sink_extras(schema, self.params)
        if getattr(self.params, "transforms", False) and "dcm" not in self.plan.schema:
            raise SchemaMismatch(  # transforms: true (docs/viewing.md)
                "transforms: true needs a dcm field in its input", field="dcm", param="transforms"
            )

    @abstractmethod
    def open_writer(self, plan: ls.WritePlan) -> Any:
        """Create and open the writer, with every topic of ``plan`` registered."""

    def open(self) -> None:
        assert self.plan is not None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._w = self.open_writer(self.plan)

    def write(self, batch: Batch, input_id: str) -> None:
        assert self._w is not None and self.plan is not None
        fields, log_time = ls.encode_fields(batch, self.plan)
        extras = {t: self._extras(t) for t in self.plan.topics}
        transforms = self._transforms(batch)
        multi = getattr(self._w, "write_fields_multi", None)
        if multi is not None:  # one log-time ordered stream across the topics (MCAP)
            multi(
                [(t, {n: fields[n] for n in names}) for t, names in self.plan.topics.items()],
                batch.t_ns,
                self.plan.units,
                log_time_ns=log_time,
                extras=extras,
                encoded=[] if transforms is None else [(tf.TF_TOPIC, *transforms)],
            )
        else:
            for topic, names in self.plan.topics.items():
                self._w.write_fields(
                    topic,
                    batch.t_ns,
                    {n: fields[n] for n in names},
                    self.plan.units,
                    log_time_ns=log_time,
                    **extras[topic],
                )
            if transforms is not None:
                log, _stamp, rows = transforms
                self._w.write_batch(tf.TF_TOPIC, log, rows)
        self.rows += len(batch)

    def _transforms(self, batch: Batch) -> tuple[Any, Any, Any] | None:
        """(log times, stamps, TFMessage rows) of the batch's orientation, with
        ``transforms: true`` (docs/viewing.md); else None."""
        if not getattr(self.params, "transforms", False):
            return None
        assert self.plan is not None
        return tf.tf_for_batch(batch, self.plan.log_field, self.child_frame())

    def _extras(self, topic: str) -> dict[str, Any]:
        """frame_id and covariances for ``topic`` (by its message type)."""
        msgtype = ls.rc.TOPICS[topic].msgtype if topic in ls.rc.TOPICS else None
        got = self.extras.get(msgtype)
        if got is None:
            return {"frame_id": self.params.frame_id or ls.rc.DEFAULT_FRAME_ID}
        return dict(got)

    def child_frame(self) -> str:
        """The board's frame for /tf: the ``frame_id`` parameter, else the frame_id of the
        input's IMU messages, else the default ``imu_link``."""
        return self._extras("/imu/data").get("frame_id") or ls.rc.DEFAULT_FRAME_ID

    def close(self) -> None:
        if self._w is not None:
            w, self._w = self._w, None
            w.close()

    def abort(self) -> None:
        if self._w is not None:
            w, self._w = self._w, None
            w.abort(keep=False)

    def fail(self) -> None:
        """A failed run: the earlier output stays; what was written is kept (and said)."""
        if self._w is not None:
            w, self._w = self._w, None
            w.abort(keep=bool(self.rows))  # nothing written: nothing worth keeping
            if self.rows and w.temp_path is not None:
                what = f"{self.rows:,} rows"
                self.kept = outputs.kept(w.temp_path, self.path, self.ctx.log, what)

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {"rows": self.rows, "path": str(self.path)}
        if getattr(self, "kept", None) is not None:
            out["kept_in"] = str(self.kept)
        return out
