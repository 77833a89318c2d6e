#!/usr/bin/env python3
"""Converts DeepLabv3-MobileNetV2 (ADE20K, TFLite) into the ONNX file pvmap ships.

    bench/.venv/bin/python models/convert_ade20k.py \
        ../shared/models/deeplabv3_mnv2_ade20k/deeplabv3_mnv2_ade20k_151.tflite \
        models/ade20k/deeplabv3_mnv2_ade20k.onnx

Reads the TFLite flatbuffer (`tflite` package) and writes ONNX (`onnx` package), opset 13,
NCHW, input `image` [1, 3, H, W] (RGB scaled as x / 127.5 - 1; H, W symbolic), output
`logits` [1, 151, H, W]. What changes on the way, none of it changing the arithmetic beyond
float rounding:

- the int8 weights stay int8, each behind a DequantizeLinear (per-tensor scale as published,
  per-channel where a batch norm was folded in), so the file is as small as the TFLite one;
- each SPACE_TO_BATCH_ND -> DEPTHWISE_CONV_2D -> BATCH_TO_SPACE_ND triple (TensorFlow's atrous
  convolution) becomes one dilated depthwise Conv, with the pads the triple implies;
- the MUL/ADD batch norm after those triples is folded into the convolution (weights' scales and
  bias), fused RELU6 becomes Clip(0, 6);
- the 65x65 AVERAGE_POOL_2D over the whole feature map becomes GlobalAveragePool, SAME padding
  becomes auto_pad SAME_UPPER, and each RESIZE_BILINEAR takes its size from the tensor it is
  resized to match (Shape -> Slice -> Concat), resizes onto the same size are dropped: the file
  runs at any input size, not only the released 513x513 (the TFLite model is fixed to it);
- TensorFlow's align_corners resize is Resize(linear, coordinate_transformation_mode
  align_corners).

Checks itself: the ONNX file is run by onnxruntime and by the TFLite runtime on the given
images (default: a synthetic gradient) and their labels compared.
"""

import argparse
import sys

import numpy as np
import onnx
import tflite
from onnx import TensorProto, helper, numpy_helper

OPS = {v: k for k, v in tflite.BuiltinOperator.__dict__.items() if not k.startswith("_")}
RELU, RELU6 = 1, 3


class Converter:
    def __init__(self, path):
        self.buf = open(path, "rb").read()
        self.model = tflite.Model.GetRootAsModel(self.buf, 0)
        self.graph = self.model.Subgraphs(0)
        self.nodes, self.inits = [], []
        self.names = {}  # tflite tensor index -> onnx value name
        self.counter = 0
        self.consumers = {}
        for i in range(self.graph.OperatorsLength()):
            op = self.graph.Operators(i)
            for j in range(op.InputsLength()):
                self.consumers.setdefault(op.Inputs(j), []).append(i)

    # --- tensors -------------------------------------------------------------------------
    def tensor(self, i):
        return self.graph.Tensors(i)

    def shape(self, i):
        return [int(d) for d in self.tensor(i).ShapeAsNumpy()]

    def const(self, i):
        """(values, scale, zero point) of a constant tensor, or None."""
        t = self.tensor(i)
        data = self.model.Buffers(t.Buffer()).DataAsNumpy()
        if isinstance(data, int) or data.size == 0:
            return None
        dtype = {0: np.float32, 2: np.int32, 4: np.int64, 9: np.int8, 3: np.uint8}[t.Type()]
        values = data.view(dtype).reshape(self.shape(i))
        q = t.Quantization()
        if t.Type() == 9:
            scale = q.ScaleAsNumpy().astype(np.float64)
            zero = q.ZeroPointAsNumpy()
            if np.any(zero != 0):
                sys.exit(f"tensor {i}: asymmetric int8 weights are not expected")
            return values, scale, int(q.QuantizedDimension())
        return values, None, None

    def fresh(self, stem):
        self.counter += 1
        return f"{stem}_{self.counter}"

    def value(self, i):
        return self.names[i]

    def add_init(self, name, array):
        self.inits.append(numpy_helper.from_array(array, name))
        return name

    def weight(self, q, scale, bias, layout):
        """A convolution weight as int8 + DequantizeLinear (or float), OIHW."""
        name = self.fresh("w")
        if scale is None:
            return self.add_init(name, q.astype(np.float32))
        self.add_init(name + "_q", q)
        self.add_init(name + "_scale", scale.astype(np.float32))
        zero = np.zeros(scale.shape, np.int8)
        self.add_init(name + "_zero", zero)
        attrs = {"axis": 0} if scale.size > 1 else {}
        self.nodes.append(
            helper.make_node(
                "DequantizeLinear", [name + "_q", name + "_scale", name + "_zero"], [name], **attrs
            )
        )
        return name

    def activation(self, name, code, stem):
        if code == 0:
            return name
        out = self.fresh(stem + "_act")
        if code == RELU:
            self.nodes.append(helper.make_node("Relu", [name], [out]))
        elif code == RELU6:
            lo = self.add_init(self.fresh("zero"), np.array(0.0, np.float32))
            hi = self.add_init(self.fresh("six"), np.array(6.0, np.float32))
            self.nodes.append(helper.make_node("Clip", [name, lo, hi], [out]))
        else:
            sys.exit(f"fused activation {code} is not handled")
        return out

    # --- operators -----------------------------------------------------------------------
    def options(self, op, cls):
        o = cls()
        t = op.BuiltinOptions()
        o.Init(t.Bytes, t.Pos)
        return o

    def weights_of(self, i):
        """The weight behind tensor i, through a DEQUANTIZE op if there is one."""
        c = self.const(i)
        if c is not None:
            return c
        producer = self.dequantized.get(i)
        if producer is None:
            sys.exit(f"tensor {i} ({self.tensor(i).Name()}) is not a constant")
        return producer

    def conv(self, x, w_oihw, scale, bias, group, strides, dilations, pads, stem, act):
        wname = self.weight(w_oihw, scale, bias, "oihw")
        bname = self.add_init(self.fresh("b"), bias.astype(np.float32))
        out = self.fresh(stem)
        attrs = dict(
            group=group,
            strides=strides,
            dilations=dilations,
            kernel_shape=list(w_oihw.shape[2:]),
        )
        kernel = w_oihw.shape[2:]
        if pads == "SAME" and strides == [1, 1] and all(k % 2 == 1 for k in kernel):
            # Stride 1, odd kernel: TensorFlow's SAME is (k - 1) d / 2 on each side at any size.
            attrs["pads"] = [(k - 1) * d // 2 for k, d in zip(kernel, dilations)] * 2
        elif pads == "SAME":
            if dilations != [1, 1]:
                sys.exit("a strided dilated SAME convolution is not handled")
            attrs["auto_pad"] = "SAME_UPPER"
        else:
            attrs["pads"] = pads
        self.nodes.append(helper.make_node("Conv", [x, wname, bname], [out], **attrs))
        return self.activation(out, act, stem)

    def sized_like(self, x, reference, mode):
        shape_x = self.fresh("shape")
        shape_r = self.fresh("shape")
        self.nodes.append(helper.make_node("Shape", [x], [shape_x]))
        self.nodes.append(helper.make_node("Shape", [reference], [shape_r]))
        nc = self.fresh("nc")
        hw = self.fresh("hw")
        s0 = self.add_init(self.fresh("i"), np.array([0], np.int64))
        s2 = self.add_init(self.fresh("i"), np.array([2], np.int64))
        s4 = self.add_init(self.fresh("i"), np.array([4], np.int64))
        self.nodes.append(helper.make_node("Slice", [shape_x, s0, s2], [nc]))
        self.nodes.append(helper.make_node("Slice", [shape_r, s2, s4], [hw]))
        sizes = self.fresh("sizes")
        self.nodes.append(helper.make_node("Concat", [nc, hw], [sizes], axis=0))
        out = self.fresh("resize")
        self.nodes.append(
            helper.make_node(
                "Resize",
                [x, "", "", sizes],
                [out],
                mode="linear",
                coordinate_transformation_mode=mode,
            )
        )
        return out

    def run(self):
        g = self.graph
        (inp,) = [g.Inputs(i) for i in range(g.InputsLength())]
        (outp,) = [g.Outputs(i) for i in range(g.OutputsLength())]
        self.names[inp] = "image"
        # DEQUANTIZE ops of constant weights, resolved up front (the file may list one after
        # the SPACE_TO_BATCH_ND that starts the triple reading it).
        self.dequantized = {}
        for k in range(g.OperatorsLength()):
            op = g.Operators(k)
            if self.opname(op) == "DEQUANTIZE":
                self.dequantized[op.Outputs(0)] = self.const(op.Inputs(0))
        skip = set()
        input_hw = self.shape(inp)[1:3]
        for k in range(g.OperatorsLength()):
            if k in skip:
                continue
            op = g.Operators(k)
            code = self.model.OperatorCodes(op.OpcodeIndex())
            name = OPS[max(code.BuiltinCode(), code.DeprecatedBuiltinCode())]
            ins = [op.Inputs(j) for j in range(op.InputsLength())]
            out = op.Outputs(0)
            if name == "DEQUANTIZE":
                continue
            elif name == "CONV_2D":
                o = self.options(op, tflite.Conv2DOptions)
                q, scale, _ = self.weights_of(ins[1])
                bias = self.const(ins[2])[0]
                w = np.ascontiguousarray(q.transpose(0, 3, 1, 2))
                pads = "SAME" if o.Padding() == 0 else [0, 0, 0, 0]
                self.names[out] = self.conv(
                    self.value(ins[0]), w, scale, bias, 1,
                    [o.StrideH(), o.StrideW()], [o.DilationHFactor(), o.DilationWFactor()],
                    pads, "conv", o.FusedActivationFunction(),
                )
            elif name == "DEPTHWISE_CONV_2D":
                o = self.options(op, tflite.DepthwiseConv2DOptions)
                q, scale, _ = self.weights_of(ins[1])
                bias = self.const(ins[2])[0]
                w = np.ascontiguousarray(q.transpose(3, 0, 1, 2))  # 1HWC -> C1HW
                pads = "SAME" if o.Padding() == 0 else [0, 0, 0, 0]
                self.names[out] = self.conv(
                    self.value(ins[0]), w, scale, bias, w.shape[0],
                    [o.StrideH(), o.StrideW()], [o.DilationHFactor(), o.DilationWFactor()],
                    pads, "dwconv", o.FusedActivationFunction(),
                )
            elif name == "SPACE_TO_BATCH_ND":
                self.atrous(k, op, skip)
            elif name == "ADD":
                o = self.options(op, tflite.AddOptions)
                a, b = ins
                if self.const(b) is not None or self.const(a) is not None:
                    sys.exit(f"op {k}: ADD of a constant outside a batch norm")
                res = self.fresh("add")
                self.nodes.append(helper.make_node("Add", [self.value(a), self.value(b)], [res]))
                self.names[out] = self.activation(res, o.FusedActivationFunction(), "add")
            elif name == "AVERAGE_POOL_2D":
                o = self.options(op, tflite.Pool2DOptions)
                hw = self.shape(ins[0])[1:3]
                if [o.FilterHeight(), o.FilterWidth()] != hw or o.Padding() != 1:
                    sys.exit(f"op {k}: only a pool over the whole map is handled")
                res = self.fresh("pool")
                self.nodes.append(helper.make_node("GlobalAveragePool", [self.value(ins[0])], [res]))
                self.names[out] = res
            elif name == "RESIZE_BILINEAR":
                o = self.options(op, tflite.ResizeBilinearOptions)
                src_hw = self.shape(ins[0])[1:3]
                dst_hw = [int(v) for v in self.const(ins[1])[0]]
                if src_hw == dst_hw:
                    self.names[out] = self.value(ins[0])
                    continue
                mode = (
                    "align_corners" if o.AlignCorners()
                    else "half_pixel" if o.HalfPixelCenters() else "asymmetric"
                )
                self.names[out] = self.sized_like(
                    self.value(ins[0]), self.reference(k, dst_hw, input_hw, inp), mode
                )
            elif name == "CONCATENATION":
                o = self.options(op, tflite.ConcatenationOptions)
                if o.Axis() not in (3, -1):
                    sys.exit(f"op {k}: concatenation along axis {o.Axis()}")
                res = self.fresh("concat")
                self.nodes.append(
                    helper.make_node("Concat", [self.value(i) for i in ins], [res], axis=1)
                )
                self.names[out] = self.activation(res, o.FusedActivationFunction(), "concat")
            else:
                sys.exit(f"op {k}: {name} is not handled")
        self.nodes.append(helper.make_node("Identity", [self.value(outp)], ["logits"]))
        classes = self.shape(outp)[3]
        graph = helper.make_graph(
            self.nodes,
            "deeplabv3_mnv2_ade20k",
            [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, "height", "width"])],
            [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, classes, "height", "width"])],
            self.inits,
        )
        model = helper.make_model(
            graph, producer_name="pvmap models/convert_ade20k.py",
            opset_imports=[helper.make_opsetid("", 13)],
        )
        model.ir_version = 7
        onnx.checker.check_model(model)
        return model

    def reference(self, k, dst_hw, input_hw, inp):
        """The latest value before op k whose spatial size is dst_hw (the input for its size)."""
        if dst_hw == input_hw:
            return "image"
        for j in range(k - 1, -1, -1):
            op = self.graph.Operators(j)
            o = op.Outputs(0)
            if o in self.names and self.shape(o)[1:3] == dst_hw and self.shape(o)[0] == 1:
                return self.names[o]
        sys.exit(f"op {k}: no value of size {dst_hw} to resize to")

    def atrous(self, k, op, skip):
        """SPACE_TO_BATCH_ND -> DEPTHWISE_CONV_2D -> BATCH_TO_SPACE_ND [-> MUL -> ADD]."""
        g = self.graph
        x = op.Inputs(0)
        block = [int(v) for v in self.const(op.Inputs(1))[0]]
        paddings = self.const(op.Inputs(2))[0]
        s2b_out = op.Outputs(0)
        (dw_k,) = self.consumers[s2b_out]
        dw = g.Operators(dw_k)
        (b2s_k,) = self.consumers[dw.Outputs(0)]
        b2s = g.Operators(b2s_k)
        crops = self.const(b2s.Inputs(2))[0]
        o = self.options(dw, tflite.DepthwiseConv2DOptions)
        if o.Padding() != 1 or o.StrideH() != 1 or o.StrideW() != 1:
            sys.exit(f"op {dw_k}: atrous depthwise must be VALID, stride 1")
        q, scale, _ = self.weights_of(dw.Inputs(1))
        bias = self.const(dw.Inputs(2))[0].astype(np.float64)
        w = np.ascontiguousarray(q.transpose(3, 0, 1, 2))
        kh, kw = w.shape[2:]
        in_hw = self.shape(x)[1:3]
        out_hw = self.shape(b2s.Outputs(0))[1:3]
        pads_begin = [int(paddings[a][0] - crops[a][0]) for a in range(2)]
        pads_end = [
            int((out_hw[a] - 1) + (kk - 1) * block[a] - (in_hw[a] - 1) - pads_begin[a])
            for a, kk in enumerate((kh, kw))
        ]
        skip.update([dw_k, b2s_k])
        out = b2s.Outputs(0)
        act = o.FusedActivationFunction()
        # A batch norm as MUL by a constant then ADD of a constant, folded in.
        scale = np.broadcast_to(scale, (w.shape[0],)).astype(np.float64)
        consumers = self.consumers.get(out, [])
        if len(consumers) == 1 and act == 0:
            mul = g.Operators(consumers[0])
            if self.opname(mul) == "MUL" and self.const(mul.Inputs(1)) is not None:
                s = self.const(mul.Inputs(1))[0].astype(np.float64)
                (add_k,) = self.consumers[mul.Outputs(0)]
                add = g.Operators(add_k)
                if self.opname(add) == "ADD" and self.const(add.Inputs(1)) is not None:
                    a = self.const(add.Inputs(1))[0].astype(np.float64)
                    scale = scale * s
                    bias = bias * s + a
                    act = self.options(add, tflite.AddOptions).FusedActivationFunction()
                    if self.options(mul, tflite.MulOptions).FusedActivationFunction() != 0:
                        sys.exit(f"op {consumers[0]}: activation between MUL and ADD")
                    skip.update([consumers[0], add_k])
                    out = add.Outputs(0)
        symmetric = pads_begin == pads_end and all(
            p == (kk - 1) * d // 2 for p, kk, d in zip(pads_begin, (kh, kw), block)
        )
        pads = "SAME" if symmetric else pads_begin + pads_end
        self.names[out] = self.conv(
            self.value(x), w, scale, bias, w.shape[0], [1, 1], block, pads, "atrous", act
        )

    def opname(self, op):
        code = self.model.OperatorCodes(op.OpcodeIndex())
        return OPS[max(code.BuiltinCode(), code.DeprecatedBuiltinCode())]


def check(tflite_path, onnx_path, images, size):
    """Labels of onnxruntime against the TFLite runtime on each image; returns agreements."""
    import onnxruntime as ort
    from ai_edge_litert.interpreter import Interpreter
    from PIL import Image

    interp = Interpreter(model_path=tflite_path, num_threads=2)
    interp.allocate_tensors()
    tin = interp.get_input_details()[0]["index"]
    tout = interp.get_output_details()[0]["index"]
    sess = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    agreements = []
    for path in images:
        if path == "gradient":
            yy, xx = np.mgrid[0:size, 0:size]
            rgb = np.stack([xx % 256, yy % 256, (xx + yy) % 256], -1).astype(np.uint8)
        else:
            rgb = np.asarray(Image.open(path).convert("RGB").resize((size, size), Image.BILINEAR))
        x = rgb.astype(np.float32) / 127.5 - 1.0
        interp.set_tensor(tin, x[None])
        interp.invoke()
        ref = interp.get_tensor(tout)[0].argmax(-1)
        logits = sess.run(None, {"image": x.transpose(2, 0, 1)[None].copy()})[0][0]
        got = logits.argmax(0)
        agree = float((got == ref).mean())
        agreements.append(agree)
        print(f"{path}: onnxruntime and TFLite labels agree on {100 * agree:.2f} % of pixels")
    return agreements


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("tflite")
    ap.add_argument("onnx")
    ap.add_argument("--check", nargs="*", default=["gradient"], help="images to compare on")
    args = ap.parse_args()
    model = Converter(args.tflite).run()
    onnx.save(model, args.onnx)
    n = sum(1 for _ in model.graph.node)
    print(f"wrote {args.onnx}: {n} nodes, {len(model.graph.initializer)} initializers")
    if args.check:
        worst = min(check(args.tflite, args.onnx, args.check, 513))
        if worst < 0.97:
            sys.exit(f"labels agree on only {100 * worst:.2f} % of some image's pixels")


if __name__ == "__main__":
    main()
