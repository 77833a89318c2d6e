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

With --real, a real TUM folder (rgb.txt, depth.txt, groundtruth.txt; intrinsics and distortion
given on the command line) becomes a bag and an MCAP as TUM ships its sequences: rgb8 colour,
32FC1 depth in metres (the raw units times float32(1/factor), as pvmap scales them), the
motion capture as /tf at its own rate; no folder copy is written:
  bench/.venv/bin/python bench/write_recordings.py --real --camera 517.3 516.5 318.6 255.3 \
      --distortion 0.2624 -0.9531 -0.0054 0.0026 1.1633 --depth-factor 5000 \
      ../shared/data/rgbd/rgbd_dataset_freiburg1_rpy_300_549 /tmp/fr1_rpy
The real 7-Scenes kitchen as pvmap loads it (colour registered into the depth camera by
`pvmap export`; its depth is whole millimetres, so 16UC1 is exact):
  pvmap export ../shared/data/rgbd/7scenes_redkitchen_300 --out /tmp/kitchen_tum
  bench/.venv/bin/python bench/write_recordings.py --real --depth-encoding 16UC1 \
      /tmp/kitchen_tum /tmp/kitchen
"""

import argparse
import io
import shutil
from decimal import Decimal
from pathlib import Path

import numpy as np
from PIL import Image as PilImage
from mcap.writer import CompressionType, Writer as McapWriter
from rosbags.rosbag1 import Writer as BagWriter
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

RGB_FRAME = "camera_rgb_optical_frame"


def read_list(path: Path):
    rows = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            t, name = line.split()[:2]
            rows.append((Decimal(t), name))
    return rows


def read_associations(root: Path):
    """(t_rgb, rgb, t_depth, depth) pairs: associations.txt, or rgb.txt and depth.txt paired
    by nearest time within 20 ms, each image used once (the TUM benchmark's rule)."""
    if (root / "associations.txt").is_file():
        frames = []
        for line in (root / "associations.txt").read_text().splitlines():
            if not line.strip() or line.startswith("#"):
                continue
            t_rgb, rgb, t_depth, depth = line.split()
            frames.append((Decimal(t_rgb), rgb, Decimal(t_depth), depth))
        return frames
    rgb, depth = read_list(root / "rgb.txt"), read_list(root / "depth.txt")
    candidates = sorted(
        (abs(td - tr), i, j)
        for i, (tr, _) in enumerate(rgb)
        for j, (td, _) in enumerate(depth)
        if abs(td - tr) < Decimal("0.02")
    )
    used_r, used_d, pairs = set(), set(), []
    for _, i, j in candidates:
        if i not in used_r and j not in used_d:
            used_r.add(i)
            used_d.add(j)
            pairs.append((i, j))
    return [(rgb[i][0], rgb[i][1], depth[j][0], depth[j][1]) for i, j in sorted(pairs)]


def read_camera(root: Path):
    values = {}
    for line in (root / "camera.toml").read_text().splitlines():
        if "=" in line:
            k, v = (s.strip() for s in line.split("=", 1))
            values[k] = float(v)
    return values


def read_groundtruth(root: Path):
    poses = {}
    if not (root / "groundtruth.txt").is_file():
        return poses
    for line in (root / "groundtruth.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        t, *v = line.split()
        poses[Decimal(t)] = [float(x) for x in v]
    return poses


def nanoseconds(t: Decimal) -> int:
    """A time given as decimal text, in whole nanoseconds (exactly: a double of a Unix time
    in seconds is only good to ~0.2 µs)."""
    return int((t * 10**9).to_integral_value())


def decimal(t: Decimal) -> str:
    """A time as the recordings hold it (whole nanoseconds), written out exactly."""
    ns = nanoseconds(t)
    return f"{ns // 10**9}.{ns % 10**9:09d}"


def stamp(types, t: Decimal):
    ns = nanoseconds(t)
    return types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def header(types, t: Decimal, frame: str, ros1: bool):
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
    distortion = np.array(cam.get("distortion", [0.0] * 5), dtype=np.float64)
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
                ("d", distortion),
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


def write_folder(tum: Path, src: Path, records, cam):
    """The fixture's TUM folder: colour copied, depth in millimetres, ground truth at the
    frame times, written as exactly as the recordings hold them."""
    (tum / "rgb").mkdir(parents=True)
    (tum / "depth").mkdir()
    for r in records:
        shutil.copyfile(src / r["rgb_name"], tum / r["rgb_name"])
        PilImage.fromarray(r["depth_raw"]).save(tum / r["depth_name"])
    (tum / "rgb.txt").write_text(
        "# color images\n# timestamp filename\n"
        + "".join(f"{decimal(r['t_rgb'])} {r['rgb_name']}\n" for r in records)
    )
    (tum / "depth.txt").write_text(
        "# depth images\n# timestamp filename\n"
        + "".join(f"{decimal(r['t_depth'])} {r['depth_name']}\n" for r in records)
    )
    (tum / "groundtruth.txt").write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        + "".join(decimal(r["t_rgb"]) + " " + " ".join(repr(v) for v in r["pose"]) + "\n"
                  for r in records)
    )
    (tum / "camera.toml").write_text(
        "".join(f"{k} = {int(cam[k]) if k in ('width', 'height') else cam[k]}\n"
                for k in ("fx", "fy", "cx", "cy", "width", "height"))
        + "depth_factor = 1000.0\n"
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("source", type=Path, help="a TUM folder (written by `pvmap synth`, or real with --real)")
    ap.add_argument("out", type=Path)
    ap.add_argument("--real", action="store_true",
                    help="only the recordings, depth as 32FC1 in both, /tf at the ground truth's rate")
    ap.add_argument("--camera", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"))
    ap.add_argument("--distortion", type=float, nargs=5, metavar=("K1", "K2", "P1", "P2", "K3"))
    ap.add_argument("--depth-factor", type=float, help="raw depth units per metre (default: camera.toml's)")
    ap.add_argument("--frames", type=int, help="only the first N frames")
    ap.add_argument("--depth-encoding", choices=("32FC1", "16UC1"), default="32FC1",
                    help="--real: the bag's depth as metres, or as millimetres (exact only where "
                         "the raw units are whole millimetres)")
    args = ap.parse_args()
    src, out = args.source, args.out
    frames = read_associations(src)[: args.frames]
    cam = read_camera(src) if (src / "camera.toml").is_file() else {}
    if args.camera:
        cam.update(zip(("fx", "fy", "cx", "cy"), args.camera))
    if args.distortion:
        cam["distortion"] = list(args.distortion)
    factor = args.depth_factor or cam.get("depth_factor", 5000.0)
    gt = read_groundtruth(src)

    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    records = []
    for t_rgb, rgb, t_depth, depth in frames:
        png = (src / rgb).read_bytes()
        colour = np.asarray(PilImage.open(io.BytesIO(png)).convert("RGB"))
        raw = np.asarray(PilImage.open(src / depth))
        if args.real and args.depth_encoding == "16UC1":
            mm = raw.astype(np.float64) * (1000.0 / factor)
            if not np.array_equal(mm, np.round(mm)):
                raise SystemExit(f"{src / depth}: depth is not in whole millimetres; use 32FC1")
            depth_raw, units = mm.astype(np.uint16), 1000.0
        elif args.real:
            depth_raw, units = raw.astype(np.uint16), factor
        else:
            depth_raw = np.round(raw.astype(np.float64) * (1000.0 / factor)).astype(np.uint16)
            units = 1000.0
        metres = (depth_raw.astype(np.float32) * (np.float32(1.0) / np.float32(units))).astype("<f4")
        records.append(dict(t_rgb=t_rgb, colour=colour, png=png, t_depth=t_depth,
                            depth_raw=depth_raw, metres=metres, pose=gt.get(t_rgb),
                            rgb_name=rgb, depth_name=depth))
    h, w = records[0]["depth_raw"].shape
    cam.setdefault("width", w)
    cam.setdefault("height", h)
    if not args.real:
        write_folder(out / "tum", src, records, cam)
    # The motion capture: at the frame times for the fixture, at its own rate for real data.
    if args.real:
        t0, t1 = records[0]["t_rgb"] - Decimal("0.1"), records[-1]["t_rgb"] + Decimal("0.1")
        tf_poses = sorted((t, p) for t, p in gt.items() if t0 <= t <= t1)
    else:
        tf_poses = [(r["t_rgb"], r["pose"]) for r in records]
    name = src.name if args.real else "synth"

    # ROS 1 bag.
    ros1 = get_typestore(Stores.ROS1_NOETIC)
    if "tf2_msgs/msg/TFMessage" not in ros1.types:
        # Noetic's store lacks tf2_msgs; its one message, as ROS 1 defines it.
        ros1.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                         "tf2_msgs/msg/TFMessage"))
    t1 = ros1.types
    bag_path = out / f"{name}.bag"
    bag = BagWriter(bag_path)
    bag.set_compression(BagWriter.CompressionFormat.LZ4)
    with bag:
        c_rgb = bag.add_connection("/camera/rgb/image_color", "sensor_msgs/msg/Image", typestore=ros1)
        depth_topic = "/camera/depth/image" if args.real else "/camera/depth_registered/image_raw"
        c_depth = bag.add_connection(depth_topic, "sensor_msgs/msg/Image", typestore=ros1)
        c_info = bag.add_connection("/camera/rgb/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ros1)
        c_tf = bag.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ros1)
        c_imu = bag.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ros1)
        events = [(nanoseconds(t), 0, (c_tf, tf_message(t1, t, True, "world", RGB_FRAME, p)))
                  for t, p in tf_poses]
        for r in records:
            t_rgb, t_depth = r["t_rgb"], r["t_depth"]
            if args.real and args.depth_encoding == "32FC1":
                depth_msg = image(t1, t_depth, RGB_FRAME, True, w, h, "32FC1", 4 * w, r["metres"].tobytes())
            else:
                depth_msg = image(t1, t_depth, RGB_FRAME, True, w, h, "16UC1", 2 * w,
                                  r["depth_raw"].astype("<u2").tobytes())
            imu = t1["sensor_msgs/msg/Imu"](
                header=header(t1, t_rgb, "imu", True),
                orientation=t1["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.zeros(9),
                angular_velocity=t1["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=t1["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=9.81),
                linear_acceleration_covariance=np.zeros(9),
            )
            events += [
                (nanoseconds(t_rgb), 1, (c_info, camera_info(t1, t_rgb, True, cam))),
                (nanoseconds(t_rgb), 2, (c_rgb, image(t1, t_rgb, RGB_FRAME, True, w, h, "rgb8", 3 * w,
                                                      r["colour"].tobytes()))),
                (nanoseconds(t_depth), 3, (c_depth, depth_msg)),
                (nanoseconds(t_rgb), 4, (c_imu, imu)),
            ]
        for ns, _, (conn, msg) in sorted(events, key=lambda e: (e[0], e[1])):
            bag.write(conn, ns, ros1.serialize_ros1(msg, conn.msgtype))

    # MCAP of ROS 2 messages.
    ros2 = get_typestore(Stores.ROS2_HUMBLE)
    t2 = ros2.types
    mcap_path = out / f"{name}.mcap"
    with open(mcap_path, "wb") as f:
        writer = McapWriter(f, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="pvmap bench/write_recordings.py")
        channels = {}

        def channel(topic, msgtype):
            if topic not in channels:
                text, _ = ros2.generate_msgdef(msgtype, ros_version=2)
                schema = writer.register_schema(name=msgtype, encoding="ros2msg", data=text.encode())
                channels[topic] = (writer.register_channel(topic=topic, message_encoding="cdr",
                                                           schema_id=schema), msgtype)
            return channels[topic]

        start = nanoseconds(records[0]["t_rgb"])
        static = tf_message(t2, records[0]["t_rgb"], False, "world", "map", (0, 0, 0, 0, 0, 0, 1))
        events = [(start, 0, "/tf_static", "tf2_msgs/msg/TFMessage", static)]
        events += [(nanoseconds(t), 1, "/tf", "tf2_msgs/msg/TFMessage",
                    tf_message(t2, t, False, "map", RGB_FRAME, p)) for t, p in tf_poses]
        for r in records:
            t_rgb, t_depth = r["t_rgb"], r["t_depth"]
            mono = np.asarray(PilImage.fromarray(r["colour"]).convert("L").resize((40, 30)))
            events += [
                (nanoseconds(t_rgb), 2, "/camera/color/camera_info", "sensor_msgs/msg/CameraInfo",
                 camera_info(t2, t_rgb, False, cam)),
                (nanoseconds(t_rgb), 3, "/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
                 t2["sensor_msgs/msg/CompressedImage"](
                     header=header(t2, t_rgb, RGB_FRAME, False), format="png",
                     data=np.frombuffer(r["png"], dtype=np.uint8))),
                (nanoseconds(t_rgb), 4, "/camera/color/thumbnail", "sensor_msgs/msg/Image",
                 image(t2, t_rgb, RGB_FRAME, False, 40, 30, "mono8", 40, mono.tobytes())),
                (nanoseconds(t_depth), 5, "/camera/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image",
                 image(t2, t_depth, RGB_FRAME, False, w, h, "32FC1", 4 * w, r["metres"].tobytes())),
            ]
        for seq, (ns, _, topic, msgtype, msg) in enumerate(sorted(events, key=lambda e: (e[0], e[1]))):
            cid, mt = channel(topic, msgtype)
            writer.add_message(cid, ns, ros2.serialize_cdr(msg, mt), ns, sequence=seq)
        writer.finish()

    for p in (bag_path, mcap_path):
        print(f"{p}: {p.stat().st_size / 1e3:.0f} kB")
    print(f"{len(records)} frames")


if __name__ == "__main__":
    main()
