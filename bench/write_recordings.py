"""Writes the recording fixtures of tests/data/synth_recording/ from a synthetic TUM sequence.

The same frames three ways, so a test can check that pvmap reads them alike:
- tum/: a TUM folder (colour PNGs copied, depth rewritten in millimetres with
  depth_factor = 1000 in camera.toml, ground truth at the frame times);
- synth.bag: a ROS 1 bag (rosbags; LZ4 chunks) with sensor_msgs/Image rgb8 colour, 16UC1 depth
  in millimetres, CameraInfo, /tf (world -> camera_rgb_optical_frame) and an Imu topic
  that must be ignored;
- synth.mcap: an MCAP file of ROS 2 CDR messages (rosbags' serialiser, the `mcap` writer;
  zstd chunks) with CompressedImage PNG colour, 32FC1 depth in metres (the millimetres
  times float32(1/1000), as pvmap scales 16-bit depth), CameraInfo, /tf, /tf_static and a
  second, small mono8 colour topic, so that the colour topic has to be named.

Usage (with bench/.venv, which has rosbags, mcap and numpy):
  pvmap synth --frames 12 --size 160x120 --noise none --gt-spacing-m 0 --out /tmp/synth
  bench/.venv/bin/python bench/write_recordings.py /tmp/synth tests/data/synth_recording
"""

import argparse
import io
import shutil
from pathlib import Path

import numpy as np
from PIL import Image as PilImage
from mcap.writer import CompressionType, Writer as McapWriter
from rosbags.rosbag1 import Writer as BagWriter
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

RGB_FRAME = "camera_rgb_optical_frame"


def read_associations(root: Path):
    frames = []
    for line in (root / "associations.txt").read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        t_rgb, rgb, t_depth, depth = line.split()
        frames.append((float(t_rgb), rgb, float(t_depth), depth))
    return frames


def read_camera(root: Path):
    values = {}
    for line in (root / "camera.toml").read_text().splitlines():
        if "=" in line:
            k, v = (s.strip() for s in line.split("=", 1))
            values[k] = float(v)
    return values


def read_groundtruth(root: Path):
    poses = {}
    for line in (root / "groundtruth.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        v = [float(x) for x in line.split()]
        poses[v[0]] = v[1:]
    return poses


def nanoseconds(t: float) -> int:
    return int(round(t * 1e9))


def decimal(t: float) -> str:
    """A time as the recordings hold it (whole nanoseconds), written out exactly."""
    ns = nanoseconds(t)
    return f"{ns // 10**9}.{ns % 10**9:09d}"


def stamp(types, t: float):
    ns = nanoseconds(t)
    return types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def header(types, t: float, frame: str, ros1: bool):
    Header = types["std_msgs/msg/Header"]
    if ros1:
        return Header(seq=0, stamp=stamp(types, t), frame_id=frame)
    return Header(stamp=stamp(types, t), frame_id=frame)


def image(types, t, frame, ros1, width, height, encoding, step, data):
    return types["sensor_msgs/msg/Image"](
        header=header(types, t, frame, ros1),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=step,
        data=np.frombuffer(data, dtype=np.uint8),
    )


def camera_info(types, t, ros1, cam):
    fx, fy, cx, cy = cam["fx"], cam["fy"], cam["cx"], cam["cy"]
    roi = types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    return types["sensor_msgs/msg/CameraInfo"](
        header=header(types, t, RGB_FRAME, ros1),
        height=int(cam["height"]),
        width=int(cam["width"]),
        distortion_model="plumb_bob",
        **{
            (name.upper() if ros1 else name): value
            for name, value in (
                ("d", np.zeros(5)),
                ("k", np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64)),
                ("r", np.eye(3).flatten()),
                ("p", np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64)),
            )
        },
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def tf_message(types, t, ros1, parent, child, pose):
    tx, ty, tz, qx, qy, qz, qw = pose
    g = types
    transform = g["geometry_msgs/msg/Transform"](
        translation=g["geometry_msgs/msg/Vector3"](x=tx, y=ty, z=tz),
        rotation=g["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
    )
    stamped = g["geometry_msgs/msg/TransformStamped"](
        header=header(types, t, parent, ros1), child_frame_id=child, transform=transform
    )
    return g["tf2_msgs/msg/TFMessage"](transforms=[stamped])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("synth", type=Path, help="a TUM folder written by `pvmap synth`")
    ap.add_argument("out", type=Path)
    args = ap.parse_args()
    src, out = args.synth, args.out
    frames = read_associations(src)
    cam = read_camera(src)
    gt = read_groundtruth(src)
    factor = cam.get("depth_factor", 5000.0)

    if out.exists():
        shutil.rmtree(out)
    tum = out / "tum"
    (tum / "rgb").mkdir(parents=True)
    (tum / "depth").mkdir()
    records = []  # (t_rgb, rgb HxWx3 uint8, png bytes, t_depth, depth_mm HxW uint16, pose)
    for t_rgb, rgb, t_depth, depth in frames:
        png = (src / rgb).read_bytes()
        colour = np.asarray(PilImage.open(io.BytesIO(png)).convert("RGB"))
        raw = np.asarray(PilImage.open(src / depth)).astype(np.float64)
        depth_mm = np.round(raw * (1000.0 / factor)).astype(np.uint16)
        shutil.copyfile(src / rgb, tum / rgb)
        PilImage.fromarray(depth_mm).save(tum / depth)
        records.append((t_rgb, colour, png, t_depth, depth_mm, gt[t_rgb], rgb, depth))

    (tum / "rgb.txt").write_text(
        "# color images\n# timestamp filename\n"
        + "".join(f"{decimal(r[0])} {r[6]}\n" for r in records)
    )
    (tum / "depth.txt").write_text(
        "# depth images\n# timestamp filename\n"
        + "".join(f"{decimal(r[3])} {r[7]}\n" for r in records)
    )
    (tum / "groundtruth.txt").write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        + "".join(decimal(r[0]) + " " + " ".join(repr(v) for v in r[5]) + "\n" for r in records)
    )
    (tum / "camera.toml").write_text(
        "".join(f"{k} = {int(cam[k]) if k in ('width', 'height') else cam[k]}\n"
                for k in ("fx", "fy", "cx", "cy", "width", "height"))
        + "depth_factor = 1000.0\n"
    )

    # ROS 1 bag.
    ros1 = get_typestore(Stores.ROS1_NOETIC)
    if "tf2_msgs/msg/TFMessage" not in ros1.types:
        # Noetic's store lacks tf2_msgs; its one message, as ROS 1 defines it.
        ros1.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                         "tf2_msgs/msg/TFMessage"))
    t1 = ros1.types
    bag_path = out / "synth.bag"
    bag = BagWriter(bag_path)
    bag.set_compression(BagWriter.CompressionFormat.LZ4)
    with bag:
        c_rgb = bag.add_connection("/camera/rgb/image_color", "sensor_msgs/msg/Image", typestore=ros1)
        c_depth = bag.add_connection(
            "/camera/depth_registered/image_raw", "sensor_msgs/msg/Image", typestore=ros1
        )
        c_info = bag.add_connection("/camera/rgb/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ros1)
        c_tf = bag.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ros1)
        c_imu = bag.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ros1)
        for t_rgb, colour, _, t_depth, depth_mm, pose, _, _ in records:
            h, w = depth_mm.shape
            ns = nanoseconds(t_rgb)
            msgs = [
                (c_tf, tf_message(t1, t_rgb, True, "world", RGB_FRAME, pose)),
                (c_info, camera_info(t1, t_rgb, True, cam)),
                (c_rgb, image(t1, t_rgb, RGB_FRAME, True, w, h, "rgb8", 3 * w, colour.tobytes())),
                (c_depth, image(t1, t_depth, RGB_FRAME, True, w, h, "16UC1", 2 * w,
                                depth_mm.astype("<u2").tobytes())),
            ]
            imu = t1["sensor_msgs/msg/Imu"](
                header=header(t1, t_rgb, "imu", True),
                orientation=t1["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.zeros(9),
                angular_velocity=t1["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=t1["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=9.81),
                linear_acceleration_covariance=np.zeros(9),
            )
            msgs.append((c_imu, imu))
            for conn, msg in msgs:
                bag.write(conn, ns, ros1.serialize_ros1(msg, conn.msgtype))

    # MCAP of ROS 2 messages.
    ros2 = get_typestore(Stores.ROS2_HUMBLE)
    t2 = ros2.types
    mcap_path = out / "synth.mcap"
    with open(mcap_path, "wb") as f:
        w = McapWriter(f, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="pvmap bench/write_recordings.py")
        channels = {}

        def channel(topic, msgtype):
            if topic not in channels:
                text, _ = ros2.generate_msgdef(msgtype, ros_version=2)
                schema = w.register_schema(name=msgtype, encoding="ros2msg", data=text.encode())
                channels[topic] = (w.register_channel(topic=topic, message_encoding="cdr", schema_id=schema), msgtype)
            return channels[topic]

        scale = np.float32(1.0) / np.float32(1000.0)
        static = tf_message(t2, records[0][0], False, "world", "map", (0, 0, 0, 0, 0, 0, 1))
        cid, mt = channel("/tf_static", "tf2_msgs/msg/TFMessage")
        w.add_message(cid, nanoseconds(records[0][0]), ros2.serialize_cdr(static, mt), nanoseconds(records[0][0]))
        for seq, (t_rgb, colour, png, t_depth, depth_mm, pose, _, _) in enumerate(records):
            h, wd = depth_mm.shape
            metres = (depth_mm.astype(np.float32) * scale).astype("<f4")
            mono = np.asarray(PilImage.fromarray(colour).convert("L").resize((40, 30)))
            msgs = [
                ("/tf", "tf2_msgs/msg/TFMessage", tf_message(t2, t_rgb, False, "map", RGB_FRAME, pose)),
                ("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo", camera_info(t2, t_rgb, False, cam)),
                ("/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
                 t2["sensor_msgs/msg/CompressedImage"](
                     header=header(t2, t_rgb, RGB_FRAME, False), format="png",
                     data=np.frombuffer(png, dtype=np.uint8))),
                ("/camera/color/thumbnail", "sensor_msgs/msg/Image",
                 image(t2, t_rgb, RGB_FRAME, False, 40, 30, "mono8", 40, mono.tobytes())),
                ("/camera/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image",
                 image(t2, t_depth, RGB_FRAME, False, wd, h, "32FC1", 4 * wd, metres.tobytes())),
            ]
            ns = nanoseconds(t_rgb)
            for topic, msgtype, msg in msgs:
                cid, mt = channel(topic, msgtype)
                w.add_message(cid, ns, ros2.serialize_cdr(msg, mt), ns, sequence=seq)
        w.finish()

    for p in (bag_path, mcap_path):
        print(f"{p}: {p.stat().st_size / 1e3:.0f} kB")
    print(f"{tum}: {len(records)} frames")


if __name__ == "__main__":
    main()
