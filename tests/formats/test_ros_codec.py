"""Vectorised ROS codecs vs rosbags' serializers, orientation and unit conventions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from imupipe.formats import msgs
from imupipe.formats import ros_codec as rc

N = 64
FRAME_IDS = ["", "a", "imu", "imu_link", "base_link_imu_01", "bäse"]


def random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return rc.quat_to_matrix(q)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(12345)
    t = rng.integers(0, 2**31 * 10**9, N, dtype=np.int64)
    t[:3] = [0, 999_999_999, 1_000_000_000]
    phys = {
        "accel": rng.normal(size=(N, 3)) * 2,
        "gyro": rng.normal(size=(N, 3)) * 100,
        "mag": rng.normal(size=(N, 3)) * 0.5,
        "temp": rng.normal(size=N) * 30,
        "dcm": random_rotations(rng, N),
        "angles": rng.uniform(-180, 180, size=(N, 3)),
        "angles2": rng.uniform(-180, 180, size=(N, 3)),
    }
    raw = {
        name: rng.integers(-32768, 32768, size=(N, 3), dtype=np.int64)
        for name in ("accel", "gyro", "mag", "mag_ref")
    }
    raw["temp"] = rng.integers(-32768, 32768, size=N)
    raw["temp"][:2] = [-32768, 32767]
    raw["t_device_ms"] = rng.integers(0, 2**32, size=N, dtype=np.int64)
    raw["t_device_ms"][:2] = [0, 2**32 - 1]
    units = {"accel": "g", "gyro": "deg/s", "mag": "gauss", "temp": "degC"}
    return t, phys, raw, units


def reference_messages(topic, t, fields, units, frame_id, ros_version):
    """Build the messages one by one as rosbags objects, from the documented rules."""
    store = msgs.typestore(ros_version)
    T = store.types
    spec = rc.TOPICS[topic]
    out = []
    for i in range(len(t)):
        sec, nsec = divmod(int(t[i]), 10**9)
        stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        if ros_version == 1:
            header = T["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id=frame_id)
        else:
            header = T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)
        V = T["geometry_msgs/msg/Vector3"]
        if spec.msgtype == rc.IMU:
            a = np.asarray(fields["accel"][i]) * rc.STANDARD_GRAVITY
            g = np.deg2rad(np.asarray(fields["gyro"][i]))
            ocov = np.zeros(9)
            if topic == "/imu/data":
                x, y, z, w = rc.dcm_nwu_to_quat_enu(fields["dcm"][i : i + 1])[0]
            else:
                x = y = z = w = 0.0
                ocov[0] = -1.0
            msg = T[rc.IMU](
                header=header,
                orientation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
                orientation_covariance=ocov,
                angular_velocity=V(*g),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=V(*a),
                linear_acceleration_covariance=np.zeros(9),
            )
        elif spec.msgtype == rc.MAG:
            m = np.asarray(fields["mag"][i]) * 1e-4
            msg = T[rc.MAG](
                header=header, magnetic_field=V(*m), magnetic_field_covariance=np.zeros(9)
            )
        elif spec.msgtype == rc.TEMP:
            msg = T[rc.TEMP](header=header, temperature=float(fields["temp"][i]), variance=0.0)
        elif spec.msgtype == rc.RAW:
            msg = T[rc.RAW](
                header=header,
                accel=np.asarray(fields["accel"][i], dtype=np.int16),
                gyro=np.asarray(fields["gyro"][i], dtype=np.int16),
                mag=np.asarray(fields["mag"][i], dtype=np.int16),
                mag_ref=np.asarray(fields["mag_ref"][i], dtype=np.int16),
                temp=int(fields["temp"][i]),
                device_time_ms=int(fields["t_device_ms"][i]),
            )
        else:
            msg = T[rc.ATT](
                header=header,
                dcm=np.asarray(fields["dcm"][i], dtype=float).reshape(9),
                angles=np.asarray(fields["angles"][i], dtype=float),
                angles2=np.asarray(fields["angles2"][i], dtype=float),
            )
        ser = store.serialize_cdr if ros_version == 2 else store.serialize_ros1
        out.append(bytes(ser(msg, spec.msgtype)))
    return out


def topic_fields(topic, data):
    t, phys, raw, units = data
    if topic == "/imupipe/raw":
        return t, raw, {}
    return t, phys, units


@pytest.mark.parametrize("ros_version", [1, 2])
@pytest.mark.parametrize("topic", list(rc.TOPICS))
@pytest.mark.parametrize("frame_id", FRAME_IDS)
def test_encode_byte_exact_vs_rosbags(data, topic, ros_version, frame_id):
    t, fields, units = topic_fields(topic, data)
    rows = rc.encode(topic, t, fields, units, frame_id=frame_id, ros_version=ros_version)
    got = rc.as_payload_list(rows)
    want = reference_messages(topic, t, fields, units, frame_id, ros_version)
    assert got == want
    mat = rc.as_payload_matrix(rows)
    assert mat.shape == (N, len(want[0]))
    assert mat.tobytes() == b"".join(want)


@pytest.mark.parametrize("ros_version", [1, 2])
@pytest.mark.parametrize("topic", list(rc.TOPICS))
@pytest.mark.parametrize("frame_id", ["", "imu_link"])
def test_encode_into_wider_rows_is_the_same_bytes(data, topic, ros_version, frame_id):
    """``out=``: the messages written in place into their columns of wider rows (the
    MCAP writer's records), byte for byte what the plain encode gives."""
    t, fields, units = topic_fields(topic, data)
    want = rc.as_payload_matrix(
        rc.encode(topic, t, fields, units, frame_id=frame_id, ros_version=ros_version)
    )
    lay = rc.layout(rc.TOPICS[topic].msgtype, ros_version, frame_id)
    size, left, width = lay.size, 5, lay.size + 11
    rows = np.full((N, width), 0xAB, np.uint8)
    rows[:, left : left + size] = np.frombuffer(rc.template(lay), np.uint8)
    dt = np.dtype(
        {
            "names": list(lay.dtype.names),
            "formats": [lay.dtype.fields[k][0] for k in lay.dtype.names],
            "offsets": [lay.dtype.fields[k][1] + left for k in lay.dtype.names],
            "itemsize": width,
        }
    )
    out = rows.view(dt)[:, 0]
    got = rc.encode(topic, t, fields, units, frame_id=frame_id, ros_version=ros_version, out=out)
    assert got is out
    assert np.array_equal(rows[:, left : left + size], want)
    assert (rows[:, :left] == 0xAB).all() and (rows[:, left + size :] == 0xAB).all()
    with pytest.raises(ValueError, match="out must be"):
        rc.encode(topic, t[:3], fields, units, ros_version=ros_version, out=out)


@pytest.mark.parametrize("ros_version", [1, 2])
@pytest.mark.parametrize("topic", list(rc.TOPICS))
def test_decode_matches_rosbags(data, topic, ros_version):
    t, fields, units = topic_fields(topic, data)
    spec = rc.TOPICS[topic]
    payloads = reference_messages(topic, t, fields, units, "imu_link", ros_version)
    dec = rc.decode(topic, payloads, ros_version=ros_version)
    assert dec.msgtype == spec.msgtype and dec.frame_id == "imu_link" and len(dec) == N
    np.testing.assert_array_equal(dec.t_ns, t)
    assert list(dec.fields) == list(spec.fields)
    assert dec.units == dict(spec.fields)
    store = msgs.typestore(ros_version)
    des = store.deserialize_cdr if ros_version == 2 else store.deserialize_ros1
    objs = [des(p, spec.msgtype) for p in payloads]
    if spec.msgtype == rc.IMU:
        lin = np.array(
            [
                [m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z]
                for m in objs
            ]
        )
        ang = np.array(
            [[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for m in objs]
        )
        np.testing.assert_array_equal(dec.fields["accel"], lin)
        np.testing.assert_array_equal(dec.fields["gyro"], ang)
        if topic == "/imu/data":
            np.testing.assert_allclose(dec.fields["dcm"], fields["dcm"], atol=1e-14)
    elif spec.msgtype == rc.MAG:
        want = np.array(
            [[m.magnetic_field.x, m.magnetic_field.y, m.magnetic_field.z] for m in objs]
        )
        np.testing.assert_array_equal(dec.fields["mag"], want)
    elif spec.msgtype == rc.TEMP:
        np.testing.assert_array_equal(dec.fields["temp"], [m.temperature for m in objs])
    elif spec.msgtype == rc.RAW:
        for name in rc.RAW_FIELDS:
            assert dec.fields[name].dtype == np.int16
            np.testing.assert_array_equal(dec.fields[name], fields[name])
        assert dec.fields["t_device_ms"].dtype == np.uint32
        np.testing.assert_array_equal(dec.fields["t_device_ms"], fields["t_device_ms"])
    else:
        np.testing.assert_array_equal(dec.fields["dcm"], fields["dcm"])
        np.testing.assert_array_equal(dec.fields["angles"], fields["angles"])
        np.testing.assert_array_equal(dec.fields["angles2"], fields["angles2"])


@pytest.mark.parametrize("ros_version", [1, 2])
def test_physical_round_trip_units(data, ros_version):
    t, phys, _raw, units = data
    rows = rc.encode("/imu/data", t, phys, units, ros_version=ros_version)
    dec = rc.decode("/imu/data", rc.as_payload_list(rows), ros_version=ros_version)
    accel_g = rc.convert_units(dec.fields["accel"], "accel", "m/s^2", "g")
    gyro_d = rc.convert_units(dec.fields["gyro"], "gyro", "rad/s", "deg/s")
    np.testing.assert_allclose(accel_g, phys["accel"], rtol=1e-15, atol=0)
    np.testing.assert_allclose(gyro_d, phys["gyro"], rtol=1e-15, atol=0)
    rows = rc.encode("/imu/mag", t, phys, {"mag": "uT"}, ros_version=ros_version)
    dec = rc.decode("/imu/mag", rows, ros_version=ros_version)
    np.testing.assert_allclose(dec.fields["mag"], phys["mag"] * 1e-6, rtol=1e-15)
    np.testing.assert_allclose(
        rc.convert_units(dec.fields["mag"], "mag", "T", "uT"), phys["mag"], rtol=1e-15
    )


@pytest.mark.parametrize("ros_version", [1, 2])
def test_decode_mixed_frame_ids_and_fallback(data, ros_version):
    """Different frame_id lengths (some giving equal message sizes) and big-endian CDR."""
    t, phys, _raw, units = data
    fids = [FRAME_IDS[i % len(FRAME_IDS)] for i in range(N)]
    payloads = [
        reference_messages(
            "/imu/mag", t[i : i + 1], {"mag": phys["mag"][i : i + 1]}, units, fid, ros_version
        )[0]
        for i, fid in enumerate(fids)
    ]
    store = msgs.typestore(ros_version)
    if ros_version == 2:  # a few big-endian messages go through rosbags' deserializer
        for i in (3, 10):
            obj = store.deserialize_cdr(payloads[i], rc.MAG)
            payloads[i] = bytes(store.serialize_cdr(obj, rc.MAG, little_endian=False))
            assert payloads[i][:2] == b"\x00\x00"
    dec = rc.decode("/imu/mag", payloads, ros_version=ros_version)
    np.testing.assert_array_equal(dec.t_ns, t)
    np.testing.assert_allclose(dec.fields["mag"], phys["mag"] * 1e-4, rtol=1e-15)
    assert dec.frame_id == fids[0]
    # same size, different frame_id lengths: CDR padding makes "a".."imu" all 16 bytes
    if ros_version == 2:
        sizes = {len(p) for p, f in zip(payloads, fids, strict=True) if f in ("", "a", "imu")}
        assert len(sizes) == 1


def test_imu_availability_markers(data):
    t, phys, _raw, units = data
    dcm = phys["dcm"].copy()
    dcm[5] = np.nan
    rows = rc.encode("/imu/data", t, {"dcm": dcm}, units)
    assert (rows["linear_acceleration_covariance"][:, 0] == -1).all()
    assert (rows["angular_velocity_covariance"][:, 0] == -1).all()
    assert rows["orientation_covariance"][5, 0] == -1
    assert (rows["orientation"][5] == 0).all()
    assert (rows["orientation_covariance"][np.arange(N) != 5, 0] == 0).all()
    dec = rc.decode("/imu/data", rows)
    assert np.isnan(dec.fields["accel"]).all() and np.isnan(dec.fields["gyro"]).all()
    assert np.isnan(dec.fields["dcm"][5]).all()
    ok = np.arange(N) != 5
    np.testing.assert_allclose(dec.fields["dcm"][ok], dcm[ok], atol=1e-14)
    # /imu/data_raw never carries orientation, even if the stream has a DCM
    rows = rc.encode("/imu/data_raw", t, phys, units)
    assert (rows["orientation_covariance"][:, 0] == -1).all()
    assert "dcm" not in rc.decode("/imu/data_raw", rows).fields


def test_attitude_missing_fields_are_nan(data):
    t, phys, _raw, _units = data
    rows = rc.encode("/imupipe/attitude", t, {"dcm": phys["dcm"], "angles": phys["angles"]})
    dec = rc.decode("/imupipe/attitude", rows)
    assert np.isnan(dec.fields["angles2"]).all()
    np.testing.assert_array_equal(dec.fields["angles"], phys["angles"])
    rows = rc.encode("/imupipe/attitude", t, {"angles2": phys["angles2"]})
    dec = rc.decode("/imupipe/attitude", rows)
    assert np.isnan(dec.fields["dcm"]).all() and np.isnan(dec.fields["angles"]).all()


def test_raw_validation(data):
    t, _phys, raw, _units = data
    bad = dict(raw, accel=raw["accel"].copy())
    bad["accel"][0, 0] = 40000
    with pytest.raises(ValueError, match="accel"):
        rc.encode("/imupipe/raw", t, bad)
    with pytest.raises(ValueError, match="non-integer"):
        rc.encode("/imupipe/raw", t, dict(raw, gyro=raw["gyro"] + 0.5))
    with pytest.raises(ValueError, match="lsb"):
        rc.encode("/imupipe/raw", t, raw, {"accel": "g"})
    # integral floats (e.g. from CSV) are fine; absent raw fields are 0
    rows = rc.encode("/imupipe/raw", t, {"temp": raw["temp"].astype(float)})
    dec = rc.decode("/imupipe/raw", rows)
    np.testing.assert_array_equal(dec.fields["temp"], raw["temp"])
    assert (dec.fields["accel"] == 0).all() and (dec.fields["t_device_ms"] == 0).all()


def test_stamp_range():
    with pytest.raises(ValueError, match="range"):
        rc.encode("/imu/temperature", np.array([2**31 * 10**9]), {"temp": [1.0]})
    with pytest.raises(ValueError, match="range"):
        rc.encode("/imu/temperature", np.array([-1]), {"temp": [1.0]}, ros_version=1)
    rows = rc.encode("/imu/temperature", np.array([-1]), {"temp": [1.0]})
    assert rc.decode("/imu/temperature", rows).t_ns.tolist() == [-1]


def test_empty_batches():
    for topic in rc.TOPICS:
        for v in (1, 2):
            rows = (
                rc.encode(topic, np.zeros(0, np.int64), {}, ros_version=v)
                if topic
                not in (
                    "/imu/mag",
                    "/imu/temperature",
                )
                else None
            )
            dec = rc.decode(topic, [] if rows is None else rows, ros_version=v)
            assert len(dec) == 0
            assert set(dec.fields) == set(rc.TOPICS[topic].fields)


# ------------------------------------------------------------------ orientation


def test_known_orientations():
    # body aligned with NWU: body x = North = ENU y -> yaw +90 deg about Up
    q = rc.dcm_nwu_to_quat_enu(np.eye(3)[None])[0]
    np.testing.assert_allclose(q, [0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)], atol=1e-15)
    # body x pointing East, z Up: rows of the DCM are the body axes in NWU
    east = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(rc.dcm_nwu_to_quat_enu(east[None])[0], [0, 0, 0, 1], atol=1e-15)
    # upside down, body x North: roll 180 deg about body x, then the +90 yaw
    flipped = np.diag([1.0, -1.0, -1.0])
    q = rc.dcm_nwu_to_quat_enu(flipped[None])[0]
    r = rc.quat_to_matrix(q[None])[0]
    np.testing.assert_allclose(r @ [0, 0, 1], [0, 0, -1], atol=1e-15)  # body z points down
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-15)  # body x points north


def test_quaternion_rotates_body_into_enu():
    rng = np.random.default_rng(7)
    dcm = random_rotations(rng, 200)
    q = rc.dcm_nwu_to_quat_enu(dcm)
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-15)
    r = rc.quat_to_matrix(q)
    v_nwu = rng.normal(size=(200, 3))
    v_body = np.einsum("nij,nj->ni", dcm, v_nwu)
    v_enu = np.stack([-v_nwu[:, 1], v_nwu[:, 0], v_nwu[:, 2]], axis=1)  # E=-W, N, U
    np.testing.assert_allclose(np.einsum("nij,nj->ni", r, v_body), v_enu, atol=1e-13)


def test_dcm_quaternion_round_trip():
    rng = np.random.default_rng(8)
    dcm = random_rotations(rng, 1000)
    # include the Shepperd branch edge cases (trace ~ -1, 180 deg rotations)
    dcm[:3] = [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    back = rc.quat_enu_to_dcm_nwu(rc.dcm_nwu_to_quat_enu(dcm))
    np.testing.assert_allclose(back, dcm, atol=1e-14)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    np.testing.assert_allclose(rc.dcm_nwu_to_quat_enu(rc.quat_enu_to_dcm_nwu(q)), q, atol=1e-14)


# ------------------------------------------------------------ registry, units, msgs


def test_convert_units():
    assert rc.convert_units([1.0], "accel", "g", "m/s^2")[0] == 9.80665
    assert rc.convert_units([180.0], "gyro", "deg/s", "rad/s")[0] == math.pi
    assert rc.convert_units([1.0], "mag", "gauss", "T")[0] == 1e-4
    assert rc.convert_units([2.0], "mag", "gauss", "uT")[0] == pytest.approx(200.0, rel=1e-15)
    with pytest.raises(ValueError, match="lsb"):
        rc.convert_units([1], "accel", "lsb", "m/s^2")
    with pytest.raises(ValueError):
        rc.convert_units([1], "mag", "au", "T")


def test_plan_topics():
    plan, skipped = rc.plan_topics(
        {
            "accel": "lsb",
            "gyro": "lsb",
            "mag": "lsb",
            "mag_ref": "lsb",
            "temp": "lsb",
            "t_device_ms": "ms",
        }
    )
    assert plan == {"/imupipe/raw": ("accel", "gyro", "mag", "mag_ref", "temp", "t_device_ms")}
    assert skipped == ()
    plan, skipped = rc.plan_topics(
        {"accel": "g", "gyro": "deg/s", "mag": "au", "temp": "degC", "dcm": "1", "angles": "deg"}
    )
    assert plan == {
        "/imu/data": ("accel", "gyro", "dcm"),
        "/imu/temperature": ("temp",),
        "/imupipe/attitude": ("dcm", "angles"),
    }
    assert skipped == ("mag",)
    plan, _ = rc.plan_topics({"accel": "m/s^2", "gyro": "rad/s", "mag": "uT"})
    assert plan == {"/imu/data_raw": ("accel", "gyro"), "/imu/mag": ("mag",)}


def test_spec_for_unknown_topic():
    spec = rc.spec_for("/my/imu", rc.IMU)
    assert spec.fields == rc.TOPICS["/imu/data"].fields
    with pytest.raises(KeyError):
        rc.spec_for("/my/thing", "std_msgs/msg/String")
    # a known topic name with a foreign type falls back to the type
    assert rc.spec_for("/imu/data", rc.MAG).fields == {"mag": "T"}


def test_message_definitions_and_hashes():
    # the well-known ROS 1 md5 sums of the standard types
    assert msgs.definition(rc.IMU, 1)[1] == "6a62c6daae103f4ff57a132d6f95cec2"
    assert msgs.definition(rc.MAG, 1)[1] == "2f3b0b43eed0c9501de0fa3ff89a45aa"
    assert msgs.definition(rc.TEMP, 1)[1] == "ff71b307acdbe7c871a5a6d7ed359100"
    # pinned: changing the shipped .msg files changes these on purpose only
    assert msgs.definition(rc.RAW, 1)[1] == "21c801b7e2859c05ea14d60407ca1754"
    assert msgs.definition(rc.ATT, 1)[1] == "56bb951f0ff98545f5c66939ba235f32"
    text1, _ = msgs.definition(rc.RAW, 1)
    assert "MSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id" in text1
    text2, rihs = msgs.definition(rc.ATT, 2)
    assert rihs.startswith("RIHS01_")
    assert text2.startswith("std_msgs/Header header\nfloat64[9] dcm\n")
    assert "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n" in text2
    assert "# DCM[r][c] row-major" in msgs.msg_text(rc.ATT)


def test_schema_text_is_self_contained(data):
    """A consumer with only the embedded ros2msg text decodes our bytes (rosbags)."""
    t, phys, raw, _units = data
    for msgtype, topic, fields in (
        (rc.RAW, "/imupipe/raw", raw),
        (rc.ATT, "/imupipe/attitude", phys),
    ):
        text, _ = msgs.definition(msgtype, 2)
        store = get_typestore(Stores.EMPTY)
        store.register(get_types_from_msg(text, msgtype))
        payload = rc.as_payload_list(rc.encode(topic, t[:2], {k: v[:2] for k, v in fields.items()}))
        obj = store.deserialize_cdr(payload[1], msgtype)
        assert obj.header.stamp.sec * 10**9 + obj.header.stamp.nanosec == t[1]
        if msgtype == rc.RAW:
            np.testing.assert_array_equal(obj.mag_ref, raw["mag_ref"][1])
        else:
            np.testing.assert_array_equal(obj.dcm, phys["dcm"][1].reshape(9))


def test_register_types_idempotent():
    store = get_typestore(Stores.ROS2_JAZZY)
    msgs.register_types(store)
    msgs.register_types(store)
    assert rc.RAW in store.fielddefs and rc.ATT in store.fielddefs


@pytest.mark.filterwarnings("ignore:invalid value encountered in matmul")
def test_orientation_is_bit_identical_on_every_path(monkeypatch):
    """The Imu orientation written to MCAP: the permutation shortcut for ENU_TO_NWUᵀ·DCMᵀ
    and the numba Shepperd cases give the very bits of the plain numpy code (matmul,
    array cases), zeros, ties, half turns and non-finite rows included."""
    from imupipe import _jit
    from imupipe.algorithm import quaternion as qm

    rng = np.random.default_rng(7)
    d = np.swapaxes(qm.ENU_TO_NWU @ qm.rotmat_from_quat(rng.normal(size=(20_000, 4))), -1, -2)
    special = np.array([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]),
                        np.diag([-1.0, -1, 1]), np.full((3, 3), np.nan)])  # fmt: skip
    d[:5] = special
    d[5, 1, 2] = np.inf
    d[6:2000] = np.round(d[6:2000], 1)  # exact zeros and equal diagonals
    with np.errstate(invalid="ignore"):
        plain = qm.quat_from_rotmat(qm.ENU_TO_NWU.T @ np.swapaxes(d, -1, -2))
    monkeypatch.setattr(qm, "numba_started", lambda: False)
    for part in (d[6:], d[2000:], d):  # without zeros (the shortcut), and with
        got = qm.quat_enu_from_dcm_nwu(part)
        assert got.tobytes() == plain[len(d) - len(part) :].tobytes()
    if _jit.numba_available():
        monkeypatch.setattr(qm, "numba_started", lambda: True)
        for part in (d[2000:], d):
            got = qm.quat_enu_from_dcm_nwu(part)
            assert got.tobytes() == plain[len(d) - len(part) :].tobytes()
