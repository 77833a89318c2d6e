#!/usr/bin/env python3
"""The shipped ADE20K segmenter in pvmap against the TFLite runtime and onnxruntime.

    bench/.venv/bin/python bench/compare_segment.py --pvmap target/release/pvmap

1. Labels: `pvmap segment IMAGES --gt ANNOTATIONS` against the TFLite runtime (ai-edge-litert)
   on the published .tflite file, preprocessed as `../shared/models/README.md` says (PIL
   bilinear stretch to 513x513, x / 127.5 - 1; argmax labels back to the image by PIL nearest):
   the share of each image's pixels where pvmap's label equals TFLite's, and both pixel
   accuracies.
2. Real kitchen frames (`--frames`, default 7-Scenes frames 100 and 200): each JPEG decoded by
   Pillow and saved as PNG, so pvmap and the reference runtimes see the same pixels. The share of
   pixels where `pvmap segment` (on the PNG) gives onnxruntime's labels (same ONNX file, Pillow's
   preprocessing) and the TFLite runtime's, for the shipped card's output resize (nearest) and
   for a copy of the card with `resize = "bilinear"`, for one with `arithmetic = "float"` (the
   shipped card's is "int8"); and the same from the JPEGs themselves
   (pvmap's own JPEG decoder against Pillow's libjpeg-turbo).
3. Speed: the forward at 513x513 on 2 threads, in alternating rounds (this machine's noise comes
   in spells): `pvmap bench onnx`, onnxruntime on the same ONNX file, the TFLite runtime
   (XNNPACK) on the original; pvmap with the shipped card (integer arithmetic) and with a copy
   of it with `arithmetic = "float"`. Medians over all rounds.
"""

import argparse
import glob
import json
import os
import subprocess
import tempfile
import time

import numpy as np
from PIL import Image

SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared")
TFLITE = f"{SHARED}/models/deeplabv3_mnv2_ade20k/deeplabv3_mnv2_ade20k_151.tflite"
ONNX = os.path.join(os.path.dirname(__file__), "..", "models", "ade20k", "deeplabv3_mnv2_ade20k.onnx")
ADE = f"{SHARED}/data/labels/ade20k_val_3"
KITCHEN = f"{SHARED}/data/rgbd/7scenes_redkitchen_300"


def preprocess(path, size=513):
    img = Image.open(path).convert("RGB")
    x = np.asarray(img.resize((size, size), Image.BILINEAR)).astype(np.float32) / 127.5 - 1.0
    return img.size, x


def tflite_labels(interp, path):
    (w, h), x = preprocess(path)
    interp.set_tensor(interp.get_input_details()[0]["index"], x[None])
    interp.invoke()
    lab = interp.get_tensor(interp.get_output_details()[0]["index"])[0].argmax(-1).astype(np.uint8)
    return np.asarray(Image.fromarray(lab).resize((w, h), Image.NEAREST))


def ort_labels(sess, path):
    (w, h), x = preprocess(path)
    logits = sess.run(None, {"image": x.transpose(2, 0, 1)[None].copy()})[0][0]
    lab = logits.argmax(0).astype(np.uint8)
    return np.asarray(Image.fromarray(lab).resize((w, h), Image.NEAREST))


def pvmap_labels(binary, images, card=None):
    out = tempfile.mkdtemp(prefix="pvmap_segment_")
    cmd = [binary, "segment", *images, "--out", out]
    if card:
        cmd += ["--model", card]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return {
        p: np.asarray(Image.open(f"{out}/{os.path.splitext(os.path.basename(p))[0]}.labels.png")).astype(np.int64)
        for p in images
    }


def card_copy(folder, name, **changes):
    """A copy of the shipped card in `folder` with `key = "value"` lines changed (its model named
    by its absolute path)."""
    text = open(os.path.join(os.path.dirname(ONNX), "card.toml")).read()
    text = text.replace('file = "deeplabv3_mnv2_ade20k.onnx"', f'file = "{os.path.abspath(ONNX)}"')
    for key, (old, new) in changes.items():
        text = text.replace(f'{key} = "{old}"', f'{key} = "{new}"')
    path = f"{folder}/card_{name}.toml"
    open(path, "w").write(text)
    return path


def bilinear_card(folder):
    """Scores reach the frame by bilinear interpolation."""
    return card_copy(folder, "bilinear", resize=("nearest", "bilinear"))


def float_card(folder):
    """Float arithmetic (onnxruntime's; the shipped card's is int8)."""
    return card_copy(folder, "float", arithmetic=("int8", "float"))


def real_frames(args, interp, sess):
    """Agreement with the reference runtimes on real kitchen frames, from PNGs and JPEGs."""
    tmp = tempfile.mkdtemp(prefix="pvmap_frames_")
    jpgs = [f"{KITCHEN}/frame-{i:06d}.color.jpg" for i in args.frames]
    pngs = []
    for j in jpgs:
        png = f"{tmp}/{os.path.basename(j)[:-4]}.png"
        Image.open(j).convert("RGB").save(png)
        pngs.append(png)
    bilinear = bilinear_card(tmp)
    runs = {
        "png_nearest": pvmap_labels(args.pvmap, pngs),
        "png_bilinear": pvmap_labels(args.pvmap, pngs, bilinear),
        "png_float": pvmap_labels(args.pvmap, pngs, float_card(tmp)),
        "jpeg_nearest": pvmap_labels(args.pvmap, jpgs),
    }
    rows = {}
    for i, (j, p) in enumerate(zip(jpgs, pngs)):
        ort = ort_labels(sess, p).astype(np.int64)
        tfl = tflite_labels(interp, p).astype(np.int64)
        row = {}
        for name, labels in runs.items():
            ours = labels[p if name.startswith("png") else j]
            row[f"{name}_agree_onnxruntime"] = float((ours == ort).mean())
            row[f"{name}_agree_tflite"] = float((ours == tfl).mean())
        row["onnxruntime_agree_tflite"] = float((ort == tfl).mean())
        rows[os.path.basename(j)] = row
        print(os.path.basename(j), json.dumps(row))
    return rows


def pixel_accuracy(pred, gt):
    m = gt > 0
    return float((pred[m] == gt[m]).mean())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pvmap", default="target/release/pvmap")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--images", nargs="*", default=sorted(glob.glob(f"{ADE}/images/*.jpg")))
    ap.add_argument("--gt", default=f"{ADE}/annotations")
    ap.add_argument("--frames", type=int, nargs="*", default=[100, 200],
                    help="7-Scenes kitchen frame numbers for the real-frame agreement")
    args = ap.parse_args()
    from ai_edge_litert.interpreter import Interpreter
    import onnxruntime as ort

    interp = Interpreter(model_path=TFLITE, num_threads=2)
    interp.allocate_tensors()
    out = tempfile.mkdtemp(prefix="pvmap_segment_")
    cmd = [args.pvmap, "segment", *args.images, "--out", out]
    if args.gt and os.path.isdir(args.gt):
        cmd += ["--gt", args.gt]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    bilinear = pvmap_labels(args.pvmap, args.images, bilinear_card(out))
    labels = {}
    for path in args.images:
        stem = os.path.splitext(os.path.basename(path))[0]
        ours = np.asarray(Image.open(f"{out}/{stem}.labels.png")).astype(np.int64)
        ref = tflite_labels(interp, path).astype(np.int64)
        row = {
            "agree_with_tflite": float((ours == ref).mean()),
            "bilinear_agree_with_tflite": float((bilinear[path] == ref).mean()),
        }
        gt_path = f"{args.gt}/{stem}.png"
        if os.path.isfile(gt_path):
            gt = np.asarray(Image.open(gt_path)).astype(np.int64)
            row["pixel_accuracy_pvmap_bilinear"] = pixel_accuracy(bilinear[path], gt)
            row["pixel_accuracy_pvmap"] = pixel_accuracy(ours, gt)
            row["pixel_accuracy_tflite"] = pixel_accuracy(ref, gt)
        labels[stem] = row
        print(stem, json.dumps(row))

    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(ONNX, so, providers=["CPUExecutionProvider"])
    kitchen = real_frames(args, interp, sess) if args.frames and os.path.isdir(KITCHEN) else {}

    if args.rounds == 0:
        print(json.dumps({"labels": labels, "kitchen": kitchen}, indent=1))
        return
    # Speed, alternating rounds.
    image = args.images[0]
    _, x = preprocess(image)
    feed = {"image": x.transpose(2, 0, 1)[None].copy()}
    tin = interp.get_input_details()[0]["index"]
    times = {"pvmap": [], "pvmap_float": [], "onnxruntime": [], "tflite": []}
    floats = float_card(out)

    def timed(f, n):
        f()
        t = []
        for _ in range(n):
            s = time.perf_counter()
            f()
            t.append((time.perf_counter() - s) * 1e3)
        return t

    for r in range(args.rounds):
        res = subprocess.run(
            [args.pvmap, "bench", "onnx", "--image", image, "--threads", "2", "--repeats", str(args.repeats)],
            check=True, capture_output=True, text=True,
        )
        line = [l for l in res.stdout.splitlines() if l.startswith("{")][-1]
        times["pvmap"].append(json.loads(line)["forward_ms_median"])
        res = subprocess.run(
            [args.pvmap, "bench", "onnx", "--model", floats, "--image", image, "--threads", "2",
             "--repeats", str(args.repeats)],
            check=True, capture_output=True, text=True,
        )
        line = [l for l in res.stdout.splitlines() if l.startswith("{")][-1]
        times["pvmap_float"].append(json.loads(line)["forward_ms_median"])
        times["onnxruntime"] += timed(lambda: sess.run(None, feed), args.repeats)

        def tfl():
            interp.set_tensor(tin, x[None])
            interp.invoke()

        times["tflite"] += timed(tfl, args.repeats)
        print(f"round {r + 1}: " + ", ".join(f"{k} {np.median(v):.0f} ms" for k, v in times.items()))
    med = {k: float(np.median(v)) for k, v in times.items()}
    summary = {
        "labels": labels,
        "kitchen": kitchen,
        "forward_ms_median_513": med,
        "pvmap_over_onnxruntime": med["pvmap"] / med["onnxruntime"],
        "pvmap_over_tflite": med["pvmap"] / med["tflite"],
        "pvmap_float_over_onnxruntime": med["pvmap_float"] / med["onnxruntime"],
        "pvmap_float_over_tflite": med["pvmap_float"] / med["tflite"],
        "threads": 2,
    }
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
