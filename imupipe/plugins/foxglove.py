"""The ``foxglove`` sink: a live WebSocket server in the Foxglove protocol (foxglove-sdk).

Foxglove (desktop or web app) connects to ``ws://localhost:8765`` and sees the board:

- ``/tf``: the orientation as ``foxglove.FrameTransform`` (world -> ``frame_id``, world
  ENU, the same rotation as ``/tf`` in the files; :mod:`imupipe.formats.transforms`),
  which the 3D panel shows as a turning frame;
- the topics, fields and units the ``mcap`` sink writes (``/imupipe/raw``,
  ``/imu/data``, ``/imu/mag``, ``/imu/temperature``, ``/imupipe/attitude``;
  interfaces.md §5), as JSON messages with the ROS field names and a JSON schema each,
  so that one layout (examples/foxglove-layout.json) serves a live board and a file;
- the graph's description (and the stream's fields and units) as channel metadata and as
  read-only parameters (Foxglove's Parameters panel).

Several inputs may feed the sink (the raw source and the end of a calibration chain);
a topic is published from the first input that has its fields.

Never slowing the pipeline: :meth:`write` only converts a batch (vectorised) and hands it
to a publisher thread through a queue of at most ``queue`` samples; when the publisher
falls behind, the oldest samples are dropped and counted (``frames_dropped``). Towards
each client the SDK keeps an outbox of ``backlog`` messages and drops the oldest when a
client does not read; the SDK does not count those, so the sink counts the clients it
reported as behind (``clients_behind``). Nothing is encoded while no client subscribes.
"""

from __future__ import annotations

import collections
import importlib.util
import json
import logging
import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson
from pydantic import Field as P

from imupipe.formats import ros_codec as rc
from imupipe.formats import transforms as tf
from imupipe.hookspecs import hookimpl
from imupipe.logs import streams as ls
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.build import ParamError
from imupipe.pipeline.params import Params
from imupipe.pipeline.plugin import Sink
from imupipe.pipeline.schema import Schema

#: where the SDK says that it dropped messages for a client that does not read
SDK_DROP_LOGGER = "foxglove.websocket.connected_client.send_lossy"
#: how long close() waits for the server to say goodbye to every client
STOP_WAIT_S = 0.25

_VEC = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_HEADER = {
    "type": "object",
    "properties": {
        "stamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "frame_id": {"type": "string"},
    },
}


def _array(n: int, item: str = "number") -> dict:
    return {"type": "array", "items": {"type": item}, "minItems": n, "maxItems": n}


#: JSON schema of each live topic's message, by the ROS type the files use there
SCHEMAS: dict[str, dict[str, Any]] = {
    rc.IMU: {
        "header": _HEADER,
        "orientation": _QUAT,
        "angular_velocity": _VEC,
        "linear_acceleration": _VEC,
    },
    rc.MAG: {"header": _HEADER, "magnetic_field": _VEC},
    rc.TEMP: {"header": _HEADER, "temperature": {"type": "number"}},
    rc.RAW: {
        "header": _HEADER,
        "accel": _array(3, "integer"),
        "gyro": _array(3, "integer"),
        "mag": _array(3, "integer"),
        "mag_ref": _array(3, "integer"),
        "temp": {"type": "integer"},
        "device_time_ms": {"type": "integer"},
    },
    rc.ATT: {"header": _HEADER, "dcm": _array(9), "angles": _array(3), "angles2": _array(3)},
}
_UNITS_TEXT = {
    rc.IMU: "linear_acceleration m/s^2, angular_velocity rad/s, orientation body -> ENU world",
    rc.MAG: "magnetic_field in tesla",
    rc.TEMP: "temperature in degC",
    rc.RAW: "raw int16 readings (lsb), device time in ms",
    rc.ATT: "DCM row-major (v_body = DCM v_NWU); roll, pitch, yaw (deg) of formula 1 and 2",
}


def schema_name(msgtype: str) -> str:
    """``sensor_msgs/msg/Imu`` -> ``imupipe.Imu`` (not the ROS name: it is JSON here)."""
    return "imupipe." + msgtype.rpartition("/")[2]


def json_schema(msgtype: str) -> dict[str, Any]:
    return {
        "title": schema_name(msgtype),
        "description": _UNITS_TEXT[msgtype],
        "type": "object",
        "properties": SCHEMAS[msgtype],
    }


class FoxgloveParams(Params):
    port: int = P(8765, ge=0, le=65535, description="TCP port (0: any free port)")
    host: str = P("127.0.0.1", description="address to listen on (0.0.0.0: every interface)")
    frame_id: str = P(rc.DEFAULT_FRAME_ID, description="the board's frame (child of world)")
    queue: int = P(
        1024,
        ge=1,
        description="samples waiting for the publisher at most; older ones are dropped",
    )
    backlog: int = P(
        1024,
        ge=1,
        description="messages the server queues per client; a client that reads slower "
        "loses its oldest ones",
    )
    name: str | None = P(None, description="server name shown by Foxglove (default: imupipe)")


@dataclass
class _Route:
    """What one input publishes: topic -> fields, and the units of its stream."""

    topics: dict[str, tuple[str, ...]]
    units: dict[str, str]
    log_field: str | None
    tf: bool
    counted: bool = False  # its samples are the frames counted (the input with /tf, else the first)


class _Published(logging.LoggerAdapter):
    """The file sinks' planner speaks of fields "not written"; here they are not published."""

    def process(self, msg, kwargs):
        return "Foxglove: " + str(msg).replace("not written", "not published"), kwargs


class _SlowClients(logging.Handler):
    """Counts the SDK's reports of a client whose outbox overflowed."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.clients: set[str] = set()

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if "outbox for client" in text:
            self.clients.add(text.split("outbox for client", 1)[1].split()[0])


class Foxglove(Sink):
    """Live view in Foxglove: a WebSocket server (Foxglove protocol, foxglove-sdk) that
    publishes the orientation as foxglove.FrameTransform on /tf, the raw and calibrated
    sensor values, both formulas' roll/pitch/yaw and the temperature on the mcap sink's
    topics (JSON, one JSON schema each), and the graph's description as metadata. A slow
    client never slows the pipeline: frames are dropped (and counted) instead."""

    name = "foxglove"
    summary = "Live Foxglove view: WebSocket server (ws://localhost:8765) with /tf and sensors"
    Params = FoxgloveParams

    def __init__(self, params: FoxgloveParams, ctx):
        super().__init__(params, ctx)
        if importlib.util.find_spec("foxglove") is None:
            raise ParamError(
                "plugin", "the foxglove sink needs foxglove-sdk: pip install 'imupipe[foxglove]'"
            )
        self.routes: dict[str, _Route] = {}
        self.server: Any = None
        self.port: int | None = None
        self._queue: collections.deque = collections.deque()
        self._queued = 0
        self._cond = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._channels: dict[str, Any] = {}
        self._subscribed: dict[int, set[int]] = {}
        self._slow = _SlowClients()
        self._sdk_log_state: tuple[int, bool] | None = None
        self.frames_in = 0
        self.frames_published = 0
        self.frames_dropped = 0
        self.clients_max = 0

    # ------------------------------------------------------------------ build time

    def accept(self, schemas: Mapping[str, Schema]) -> None:
        self.schemas = dict(schemas)
        owner: dict[str, str] = {}
        tf_from: str | None = None
        log = _Published(self.ctx.log, {})
        for input_id, schema in schemas.items():
            plan = ls.plan_write(schema, None, log)
            topics = {}
            for topic, fields in plan.topics.items():
                if topic not in owner:
                    owner[topic] = input_id
                    topics[topic] = fields
            has_tf = "dcm" in plan.schema and tf_from is None
            if has_tf:
                tf_from = input_id
            self.routes[input_id] = _Route(topics, plan.units, plan.log_field, has_tf)
        counted = tf_from or next(iter(schemas))
        self.routes[counted].counted = True

    def metadata(self) -> dict[str, str]:
        """The graph's description and the stream's fields, as strings."""
        meta = {
            "imupipe.description": self.ctx.graph_description,
            "imupipe.graph": str(self.ctx.graph_file or ""),
            "imupipe.node": self.ctx.node_id,
        }
        for input_id, schema in self.schemas.items():
            meta[f"imupipe.schema.{input_id}"] = json.dumps(
                [[f.name, f.unit] for f in schema.fields]
            )
        return meta

    # -------------------------------------------------------------------- run time

    def open(self) -> None:
        import foxglove
        from foxglove.channels import FrameTransformChannel

        p = self.params
        sdk_log = logging.getLogger(SDK_DROP_LOGGER)
        self._sdk_log_state = (sdk_log.level, sdk_log.propagate)
        sdk_log.addHandler(self._slow)
        sdk_log.setLevel(logging.INFO)
        sdk_log.propagate = False  # summed up by close() instead
        self._context = context = foxglove.Context()  # the server holds it weakly
        meta = self.metadata()
        for route in self.routes.values():
            for topic in route.topics:
                msgtype = rc.TOPICS[topic].msgtype
                self._channels[topic] = foxglove.Channel(
                    topic, schema=json_schema(msgtype), context=context, metadata=meta
                )
            if route.tf:
                self._channels[tf.TF_TOPIC] = FrameTransformChannel(
                    tf.TF_TOPIC, context=context, metadata=meta
                )
        try:
            self.server = foxglove.start_server(
                name=p.name or "imupipe",
                host=p.host,
                port=p.port,
                context=context,
                capabilities=[foxglove.Capability.Parameters],
                server_listener=_Listener(self, meta),
                message_backlog_size=p.backlog,
            )
        except RuntimeError as exc:
            raise OSError(f"cannot serve on {p.host}:{p.port}: {exc}") from None
        self.port = self.server.port
        self.ctx.log.info(
            "Foxglove: serving %s (in Foxglove: Open connection -> Foxglove WebSocket)", self.url
        )
        self._thread = threading.Thread(target=self._publish_loop, name="foxglove", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        host = "localhost" if self.params.host in ("127.0.0.1", "0.0.0.0") else self.params.host
        return f"ws://{host}:{self.port or self.params.port}"

    def write(self, batch: Batch, input_id: str) -> None:
        if self._error is not None:
            raise self._error
        n = len(batch)
        if self.routes[input_id].counted:
            self.frames_in += n
        if n == 0 or not self._subscribed:
            return  # nobody listens: nothing to encode
        item = self._prepare(batch, self.routes[input_id])
        with self._cond:
            self._queue.append(item)
            self._queued += n
            while self._queued > self.params.queue:  # drop the oldest samples
                old = self._queue[0]
                k = min(len(old), self._queued - self.params.queue)
                if old.route.counted:
                    self.frames_dropped += k
                self._queued -= k
                if k == len(old):
                    self._queue.popleft()
                else:
                    self._queue[0] = old.tail(k)
            self._cond.notify()

    def _prepare(self, batch: Batch, route: _Route) -> _Frames:
        """The numbers to publish, in the topics' units, as plain arrays (vectorised)."""
        fields, log_time = _columns(batch, route)
        return _Frames(batch.t_ns.astype(np.int64), log_time, fields, route)

    def _publish_loop(self) -> None:
        try:
            while True:
                with self._cond:
                    while not self._queue and not self._stop:
                        self._cond.wait()
                    if not self._queue:
                        return
                    item = self._queue.popleft()
                    self._queued -= len(item)
                self._publish(item)
        except BaseException as exc:  # reported by the next write() or close()
            self._error = exc

    def _publish(self, fr: _Frames) -> None:
        from foxglove.messages import FrameTransform, Quaternion, Timestamp, Vector3

        frame = self.params.frame_id
        chans = self._channels
        for i in range(len(fr)):
            t = int(fr.t_ns[i])
            log_time = None if fr.log_time is None else int(fr.log_time[i])
            sec, nsec = divmod(t, 1_000_000_000)
            header = {"stamp": {"sec": sec, "nsec": nsec}, "frame_id": frame}
            for topic in fr.route.topics:
                ch = chans[topic]
                if ch.has_sinks():
                    ch.log(orjson.dumps(fr.message(topic, i, header)), log_time=log_time)
            if fr.quat is not None and chans[tf.TF_TOPIC].has_sinks():
                q = fr.quat[i]
                if math.isfinite(q[3]):
                    chans[tf.TF_TOPIC].log(
                        FrameTransform(
                            timestamp=Timestamp(sec=sec, nsec=nsec),
                            parent_frame_id=tf.PARENT_FRAME,
                            child_frame_id=frame,
                            translation=Vector3(x=0.0, y=0.0, z=0.0),
                            rotation=Quaternion(
                                x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
                            ),
                        ),
                        log_time=log_time,
                    )
            if fr.route.counted:
                self.frames_published += 1

    def close(self) -> None:
        if self._thread is not None:
            with self._cond:
                self._stop = True
                self._cond.notify()
            self._thread.join()
            self._thread = None
        if self.server is not None:
            server, self.server = self.server, None
            # The SDK's stop() waits until every client took the WebSocket close, which a
            # client that stopped reading never does: not waiting for it (its connection
            # is dropped when the process ends).
            stopper = threading.Thread(target=server.stop, name="foxglove stop", daemon=True)
            stopper.start()
            stopper.join(STOP_WAIT_S)
            if stopper.is_alive():
                self.ctx.log.warning(
                    "Foxglove: a client that stopped reading did not take the close; "
                    "not waiting for it"
                )
        sdk_log = logging.getLogger(SDK_DROP_LOGGER)
        sdk_log.removeHandler(self._slow)
        if self._sdk_log_state is not None:
            sdk_log.level, sdk_log.propagate = self._sdk_log_state
            self._sdk_log_state = None
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()
        if self._error is not None:
            error, self._error = self._error, None
            raise error
        if self.frames_dropped or self._slow.clients:
            self.ctx.log.warning(
                "Foxglove: %d samples dropped (the publisher was behind); %d clients "
                "read too slowly (the server dropped their oldest messages)",
                self.frames_dropped,
                len(self._slow.clients),
            )

    def stats(self) -> dict[str, Any]:
        return {
            "url": self.url,
            "frames_published": self.frames_published,
            "frames_dropped": self.frames_dropped,
            "clients_max": self.clients_max,
            "clients_behind": len(self._slow.clients),
        }

    # -------------------------------------------------------- server listener hooks

    def _on_subscribe(self, client_id: int, channel_id: int) -> None:
        with self._cond:
            self._subscribed.setdefault(client_id, set()).add(channel_id)
            self.clients_max = max(self.clients_max, len(self._subscribed))

    def _on_unsubscribe(self, client_id: int, channel_id: int) -> None:
        with self._cond:
            chans = self._subscribed.get(client_id)
            if chans is not None:
                chans.discard(channel_id)
                if not chans:
                    del self._subscribed[client_id]


class _Listener:
    """foxglove-sdk ServerListener: tracks subscriptions, serves read-only parameters."""

    def __init__(self, sink: Foxglove, meta: dict[str, str]):
        self.sink = sink
        self.meta = meta

    def on_subscribe(self, client, channel) -> None:
        self.sink._on_subscribe(client.id, channel.id)

    def on_unsubscribe(self, client, channel) -> None:
        self.sink._on_unsubscribe(client.id, channel.id)

    def _params(self, names=None) -> list:
        from foxglove import Parameter

        return [Parameter(k, value=v) for k, v in self.meta.items() if not names or k in names]

    def on_get_parameters(self, client, param_names, request_id=None) -> list:
        return self._params(param_names)

    def on_set_parameters(self, client, parameters, request_id=None) -> list:
        return self._params([p.name for p in parameters])  # read-only


def _columns(batch: Batch, route: _Route) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """The fields a route publishes, converted to the topics' units (NaN where absent)."""
    out: dict[str, np.ndarray] = {}
    need = {f for fields in route.topics.values() for f in fields}
    if route.tf:
        need.add("dcm")
    for name in need:
        col = np.asarray(batch.columns[name])
        unit = route.units[name]
        m = batch.mask(name)
        if unit == "lsb" or name == "t_device_ms":
            col = col.astype(np.int64)
            if m is not None:
                col = np.where(m.reshape(m.shape + (1,) * (col.ndim - 1)), col, 0)
        else:
            col = col.astype(np.float64)
            if m is not None:
                col = np.where(m.reshape(m.shape + (1,) * (col.ndim - 1)), col, np.nan)
            if name in rc.ROS_UNITS and unit != rc.ROS_UNITS[name]:
                col = rc.convert_units(col, name, unit, rc.ROS_UNITS[name])
        out[name] = col
    log_time = None
    if route.log_field is not None:
        host = np.asarray(batch.columns[route.log_field]).astype(np.int64)
        m = batch.mask(route.log_field)
        log_time = host if m is None else np.where(m, host, batch.t_ns)
    return out, log_time


def _vec3(v: np.ndarray) -> dict[str, float]:
    return dict(zip("xyz", v.tolist(), strict=True))  # orjson writes NaN as null


class _Frames:
    """A prepared batch: per-sample messages are built from these arrays on demand."""

    def __init__(self, t_ns, log_time, fields, route: _Route):
        self.t_ns = t_ns
        self.log_time = log_time
        self.fields = fields
        self.route = route
        self.quat = tf.quaternions(fields["dcm"]) if route.tf else None

    def __len__(self) -> int:
        return len(self.t_ns)

    def tail(self, k: int) -> _Frames:
        """Without its first ``k`` samples."""
        out = _Frames.__new__(_Frames)
        out.t_ns = self.t_ns[k:]
        out.log_time = None if self.log_time is None else self.log_time[k:]
        out.fields = {n: a[k:] for n, a in self.fields.items()}
        out.route = self.route
        out.quat = None if self.quat is None else self.quat[k:]
        return out

    def message(self, topic: str, i: int, header: dict) -> dict[str, Any]:
        f = self.fields
        msgtype = rc.TOPICS[topic].msgtype
        names = self.route.topics[topic]
        msg: dict[str, Any] = {"header": header}
        if msgtype == rc.IMU:
            if "dcm" in names and self.quat is not None:
                q = self.quat[i]
                msg["orientation"] = dict(zip("xyzw", q.tolist(), strict=True))
            if "gyro" in names:
                msg["angular_velocity"] = _vec3(f["gyro"][i])
            if "accel" in names:
                msg["linear_acceleration"] = _vec3(f["accel"][i])
        elif msgtype == rc.MAG:
            msg["magnetic_field"] = _vec3(f["mag"][i])
        elif msgtype == rc.TEMP:
            msg["temperature"] = float(f["temp"][i])
        elif msgtype == rc.RAW:
            for name in names:
                key = "device_time_ms" if name == "t_device_ms" else name
                msg[key] = f[name][i].tolist()
        else:  # attitude
            for name in names:
                msg[name] = f[name][i].reshape(-1).tolist()
        return msg


@hookimpl
def imupipe_register_plugins(register):
    register(Foxglove)
