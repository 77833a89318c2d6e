#!/usr/bin/env python3
"""Writes tests/data/pil/: Pillow's resizes of a real 7-Scenes kitchen frame, and onnxruntime's
output for the shipped ADE20K model on it at the model's released 513 x 513.

    bench/.venv/bin/python bench/make_pil_fixture.py

Everything is made by Pillow (13.0) and onnxruntime (1.32), the reference runtimes pvmap's
preprocessing and engine are checked against:

- `kitchen_100.png`: `7scenes_redkitchen_300/frame-000100.color.jpg` as Pillow (libjpeg-turbo)
  decodes it, so pvmap's tests see the same pixels as Pillow without pvmap's JPEG decoder.
- `crop.png`: a 96 x 72 crop of it (at x 272, y 204), and `crop_resized.bin` with
  `crop_resized.txt`: the crop resized by Pillow's BILINEAR, BICUBIC, LANCZOS and BOX filters to
  shrinking, growing, mixed and one-axis sizes; the index gives each one's filter, size and byte
  offset into the .bin (RGB, row-major).
- `nearest.txt`: Pillow's NEAREST source index of every output along one axis, for pairs of
  sizes (from, to) that include the segmenters' (513 -> 640, 513 -> 480, 160 -> 640,
  128 -> 480): an index ramp resized as a mode "I" image.
- `kitchen_100_513.png`: the whole frame stretched to 513 x 513 by BILINEAR, the model's input as
  `../shared/models/README.md` documents it.
- `kitchen_100_513_labels.png` (8-bit ids) and `kitchen_100_513_logits.txt` (997 sampled logits,
  index into the h x w x c array, value): onnxruntime on `models/ade20k/deeplabv3_mnv2_ade20k.onnx`
  with that input as x / 127.5 - 1.
"""

import os

import numpy as np
from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SHARED = os.path.join(ROOT, "..", "shared")
FRAME = f"{SHARED}/data/rgbd/7scenes_redkitchen_300/frame-000100.color.jpg"
ONNX = f"{ROOT}/models/ade20k/deeplabv3_mnv2_ade20k.onnx"
OUT = f"{ROOT}/tests/data/pil"

FILTERS = {
    "bilinear": Image.Resampling.BILINEAR,
    "bicubic": Image.Resampling.BICUBIC,
    "lanczos": Image.Resampling.LANCZOS,
    "box": Image.Resampling.BOX,
}
SIZES = [(41, 31), (150, 110), (41, 110), (96, 50), (77, 72), (1, 1)]


def main():
    import onnxruntime as ort

    os.makedirs(OUT, exist_ok=True)
    frame = Image.open(FRAME).convert("RGB")
    frame.save(f"{OUT}/kitchen_100.png", optimize=True)
    crop = frame.crop((272, 204, 272 + 96, 204 + 72))
    crop.save(f"{OUT}/crop.png")
    offset = 0
    with open(f"{OUT}/crop_resized.bin", "wb") as blob, open(f"{OUT}/crop_resized.txt", "w") as index:
        index.write("# Pillow's resizes of crop.png: filter, width, height, byte offset into crop_resized.bin (RGB)\n")
        for name, flt in FILTERS.items():
            for w, h in SIZES:
                data = np.asarray(crop.resize((w, h), flt)).tobytes()
                blob.write(data)
                index.write(f"{name}\t{w}\t{h}\t{offset}\n")
                offset += len(data)
    with open(f"{OUT}/nearest.txt", "w") as f:
        f.write("# from, to, then Pillow's NEAREST source index of each of the `to` outputs\n")
        for n, to in [(513, 640), (513, 480), (385, 640), (160, 640), (128, 480), (129, 1000), (7, 333), (300, 17)]:
            ramp = Image.fromarray(np.arange(n, dtype=np.int32)[None, :], mode="I")
            idx = np.asarray(ramp.resize((to, 1), Image.Resampling.NEAREST))[0]
            f.write(f"{n}\t{to}\t" + " ".join(map(str, idx)) + "\n")
    stretched = frame.resize((513, 513), Image.Resampling.BILINEAR)
    stretched.save(f"{OUT}/kitchen_100_513.png", optimize=True)
    x = np.asarray(stretched).astype(np.float32) / 127.5 - 1.0
    sess = ort.InferenceSession(ONNX, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    # The model is NCHW: channels first in, 151 x 513 x 513 out.
    logits = sess.run(None, {name: x.transpose(2, 0, 1)[None]})[0][0].transpose(1, 2, 0)
    labels = logits.argmax(-1).astype(np.uint8)
    Image.fromarray(labels).save(f"{OUT}/kitchen_100_513_labels.png", optimize=True)
    flat = logits.reshape(-1)
    rng = np.random.default_rng(0)
    picks = np.sort(rng.choice(flat.size, 997, replace=False))
    with open(f"{OUT}/kitchen_100_513_logits.txt", "w") as f:
        f.write("# index into the h x w x c logits of the ADE20K model at 513 x 513, value (onnxruntime)\n")
        for i in picks:
            f.write(f"{i}\t{flat[i]:.6f}\n")
    print(f"wrote {OUT}: {offset} bytes of crop resizes, labels {labels.shape}")


if __name__ == "__main__":
    main()
