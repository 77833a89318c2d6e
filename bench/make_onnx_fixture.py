#!/usr/bin/env python3
"""Writes the ONNX test fixtures of crates/onnx/tests (see tests/data/SOURCES.md).

    bench/.venv/bin/python bench/make_onnx_fixture.py

1. `tests/data/onnx/tiny_seg.onnx`: a small segmentation network in PyTorch with random
   weights (seed 0) using the operators mobile segmentation models are made of (an LR-ASPP /
   DeepLab-style head on a MobileNetV3-style trunk at reduced width): strided and dilated
   depthwise convolutions, batch norm, ReLU, HardSwish, a squeeze-excite block (global pool,
   HardSigmoid, multiply), max and average pools, a resize to another value's size
   (`F.interpolate(size=x.shape[-2:])`, exported as Shape/Slice/Concat), Concat and Add.
   Exported by `torch.onnx.export` (TorchScript exporter), its input `tiny_seg_input.bin`
   (little-endian f32, 1 x 3 x 37 x 45) and onnxruntime's output `tiny_seg_output.bin`
   (1 x 7 x 37 x 45).
   `tiny_seg_nhwc.onnx`: the same graph as TensorFlow exporters write it, NHWC input
   [1, 37, 45, 3] opened by a Transpose to NCHW and closed by one back to NHWC output.
   `tiny_upsample.onnx` (+ `_input.bin`, `_output.bin`): an FCN/U-Net-style decoder with
   transposed convolutions (k 4 s 2 p 1; k 3 s 2 p 1 output padding 1, dilation 1) and a
   softmax over channels, 1 x 4 x 9 x 11 in, 1 x 5 x 36 x 44 out.
2. `tests/data/onnx/ade20k_129_*`: the shipped ADE20K model run by onnxruntime at 129 x 129
   on `ade20k_129_input.png` (ADE_val_00000001 stretched to 129 x 129 by PIL's bilinear
   filter): the argmax labels (u8) and 997 sampled logits (index, value).
"""

import os
import struct

import numpy as np
import onnxruntime as ort
import torch
import torch.nn as nn
import torch.nn.functional as F

OUT = "tests/data/onnx"


class SqueezeExcite(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.fc1 = nn.Conv2d(c, c // 2, 1)
        self.fc2 = nn.Conv2d(c // 2, c, 1)

    def forward(self, x):
        s = F.adaptive_avg_pool2d(x, 1)
        s = F.hardsigmoid(self.fc2(F.relu(self.fc1(s))))
        return x * s


class TinySeg(nn.Module):
    def __init__(self, classes=7):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 16, 3, 2, 1, bias=False), nn.BatchNorm2d(16), nn.Hardswish())
        self.dw = nn.Sequential(nn.Conv2d(16, 16, 3, 1, 2, dilation=2, groups=16, bias=False), nn.BatchNorm2d(16), nn.ReLU())
        self.pw = nn.Sequential(nn.Conv2d(16, 24, 1), nn.BatchNorm2d(24))
        self.se = SqueezeExcite(24)
        self.down = nn.Sequential(nn.Conv2d(24, 24, 3, 2, 1, groups=24), nn.ReLU6())
        self.pool = nn.MaxPool2d(3, 1, 1)
        self.avg = nn.AvgPool2d(3, 1, 1, count_include_pad=False)
        self.head = nn.Conv2d(24 + 16, classes, 1)
        self.skip = nn.Conv2d(3, classes, 5, 1, 2)

    def forward(self, x):
        a = self.stem(x)
        b = self.dw(a)
        c = self.se(self.pw(b))
        d = self.down(c)
        d = self.pool(d) + self.avg(d)
        d = F.interpolate(d, size=a.shape[-2:], mode="bilinear", align_corners=False)
        y = self.head(torch.cat([d, a], 1))
        y = F.interpolate(y, size=x.shape[-2:], mode="bilinear", align_corners=True)
        return torch.sigmoid(y) + self.skip(x)


class TinyUpsample(nn.Module):
    def __init__(self):
        super().__init__()
        self.up1 = nn.ConvTranspose2d(4, 6, 4, 2, 1)
        self.bn = nn.BatchNorm2d(6)
        self.up2 = nn.ConvTranspose2d(6, 5, 3, 2, 1, output_padding=1, bias=False)

    def forward(self, x):
        y = F.relu(self.bn(self.up1(x)))
        return torch.softmax(self.up2(y), dim=1)


def write_f32(path, a):
    a = np.ascontiguousarray(a, dtype="<f4")
    with open(path, "wb") as f:
        f.write(a.tobytes())


def main():
    os.makedirs(OUT, exist_ok=True)
    torch.manual_seed(0)
    net = TinySeg().eval()
    # Batch-norm statistics away from the identity, so folding them is tested.
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    x = torch.randn(1, 3, 37, 45, generator=torch.Generator().manual_seed(1))
    path = f"{OUT}/tiny_seg.onnx"
    torch.onnx.export(
        net, (x,), path, input_names=["input"], output_names=["scores"],
        dynamic_axes={"input": {2: "h", 3: "w"}, "scores": {2: "h", 3: "w"}},
        opset_version=13, dynamo=False,
    )
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    y = sess.run(None, {"input": x.numpy()})[0]
    with torch.no_grad():
        ref = net(x).numpy()
    print("torch vs onnxruntime:", float(np.abs(ref - y).max()))
    write_f32(f"{OUT}/tiny_seg_input.bin", x.numpy())
    # The NHWC variant: rename the graph's input and output, Transpose at both ends.
    import onnx
    from onnx import helper

    m = onnx.load(path)
    g = m.graph
    for node in g.node:
        node.input[:] = ["input_nchw" if i == "input" else i for i in node.input]
        node.output[:] = ["scores_nchw" if o == "scores" else o for o in node.output]
    g.node.insert(0, helper.make_node("Transpose", ["input"], ["input_nchw"], perm=[0, 3, 1, 2]))
    g.node.append(helper.make_node("Transpose", ["scores_nchw"], ["scores"], perm=[0, 2, 3, 1]))
    for v, shape in ((g.input[0], [1, "h", "w", 3]), (g.output[0], [1, "h", "w", 7])):
        dims = v.type.tensor_type.shape.dim
        for d, value in zip(dims, shape):
            if isinstance(value, int):
                d.ClearField("dim_param")
                d.dim_value = value
            else:
                d.ClearField("dim_value")
                d.dim_param = value
    onnx.checker.check_model(m)
    onnx.save(m, f"{OUT}/tiny_seg_nhwc.onnx")
    s2 = ort.InferenceSession(f"{OUT}/tiny_seg_nhwc.onnx", providers=["CPUExecutionProvider"])
    y2 = s2.run(None, {"input": x.numpy().transpose(0, 2, 3, 1).copy()})[0]
    print("NHWC variant vs NCHW:", float(np.abs(y2.transpose(0, 3, 1, 2) - y).max()))
    write_f32(f"{OUT}/tiny_seg_output.bin", y)
    print(f"wrote {path} ({os.path.getsize(path)} bytes), output {y.shape}")

    # Transposed convolutions and a softmax.
    torch.manual_seed(3)
    up = TinyUpsample().eval()
    with torch.no_grad():
        up.bn.running_mean.uniform_(-0.3, 0.3)
        up.bn.running_var.uniform_(0.5, 1.5)
    xu = torch.randn(1, 4, 9, 11, generator=torch.Generator().manual_seed(4))
    upath = f"{OUT}/tiny_upsample.onnx"
    torch.onnx.export(up, (xu,), upath, input_names=["input"], output_names=["probabilities"],
                      opset_version=13, dynamo=False)
    yu = ort.InferenceSession(upath, providers=["CPUExecutionProvider"]).run(None, {"input": xu.numpy()})[0]
    with torch.no_grad():
        print("upsample torch vs onnxruntime:", float(np.abs(up(xu).numpy() - yu).max()), yu.shape)
    write_f32(f"{OUT}/tiny_upsample_input.bin", xu.numpy())
    write_f32(f"{OUT}/tiny_upsample_output.bin", yu)

    # The shipped model at 129 x 129 on a pattern.
    sess = ort.InferenceSession("models/ade20k/deeplabv3_mnv2_ade20k.onnx", providers=["CPUExecutionProvider"])
    from PIL import Image

    n = 129
    img = Image.open("../shared/data/labels/ade20k_val_3/images/ADE_val_00000001.jpg").convert("RGB")
    img = img.resize((n, n), Image.BILINEAR)
    img.save(f"{OUT}/ade20k_129_input.png")
    rgb = np.asarray(img).astype(np.float32)
    inp = (rgb / 127.5 - 1.0).transpose(2, 0, 1)[None].astype(np.float32)
    logits = sess.run(None, {"image": inp})[0][0]  # 151 x n x n
    labels = logits.argmax(0).astype(np.uint8)
    with open(f"{OUT}/ade20k_129_labels.bin", "wb") as f:
        f.write(labels.tobytes())
    rng = np.random.default_rng(2)
    flat = logits.transpose(1, 2, 0).reshape(-1)  # h, w, c order
    idx = np.sort(rng.choice(flat.size, 997, replace=False))
    with open(f"{OUT}/ade20k_129_logits.txt", "w") as f:
        f.write("# index into the h x w x c logits of the ADE20K model at 129 x 129, value (onnxruntime)\n")
        for i in idx:
            f.write(f"{i}\t{flat[i]:.7g}\n")
    print("ade20k classes present:", len(np.unique(labels)))


if __name__ == "__main__":
    main()
