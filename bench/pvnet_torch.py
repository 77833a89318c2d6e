"""PyTorch mirrors of pvmap's PixelNet and VoxelNet (crates/pvnet), for speed and equality
checks against the Rust implementation. Same layers, same order, same parameter names as
pvmap's module paths (batch norm in PyTorch's weight/bias naming), so a state dict saved from
these loads into pvmap with `pvmap_pvnet::weights::import_into` and an empty name map.

The VGG-16 trunk (the paper's), the small CPU trunk and the ResNets (18, 34, 101) are
mirrored.
"""

import torch
import torch.nn as nn
import torch.nn.functional as F


class ConvBnRelu(nn.Module):
    """pvmap `layers::ConvBnRelu`: k×k convolution ("same" padding), batch norm, ReLU."""

    def __init__(self, cin, cout, kernel):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, padding=kernel // 2)
        self.norm = nn.BatchNorm2d(cout)

    def forward(self, x):
        return F.relu(self.norm(self.conv(x)))


class Score(nn.Module):
    """pvmap `layers::Score`: a 1×1 convolution."""

    def __init__(self, cin, classes):
        super().__init__()
        self.conv = nn.Conv2d(cin, classes, 1)

    def forward(self, x):
        return self.conv(x)


class Conv3(nn.Module):
    """pvmap `backbone::Conv3`: 3×3 convolution, optional batch norm, ReLU."""

    def __init__(self, cin, cout, batch_norm):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, padding=1)
        self.norm = nn.BatchNorm2d(cout) if batch_norm else None

    def forward(self, x):
        y = self.conv(x)
        if self.norm is not None:
            y = self.norm(y)
        return F.relu(y)


class Vgg(nn.Module):
    """pvmap `backbone::Vgg`: five stages of 3×3 convolutions, each ending in a 2×2 max pool."""

    def __init__(self, widths, convs, batch_norm):
        super().__init__()
        stages, cin = [], 3
        for w, n in zip(widths, convs):
            layers = []
            for _ in range(n):
                layers.append(Conv3(cin, w, batch_norm))
                cin = w
            stages.append(nn.ModuleList(layers))
        self.stages = nn.ModuleList(stages)

    def stage(self, i, x):
        for conv in self.stages[i]:
            x = conv(x)
        return F.max_pool2d(x, 2)

    def forward(self, x):
        pool2 = self.stage(1, self.stage(0, x))
        pool3 = self.stage(2, pool2)
        pool4 = self.stage(3, pool3)
        pool5 = self.stage(4, pool4)
        return pool2, pool3, pool4, pool5


class ConvBn(nn.Module):
    """pvmap `backbone::ConvBn`: a convolution without bias ("same" padding), batch norm."""

    def __init__(self, cin, cout, kernel, stride):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False)
        self.norm = nn.BatchNorm2d(cout)

    def forward(self, x):
        return self.norm(self.conv(x))


class Block(nn.Module):
    """pvmap `backbone::Block`: basic (two 3×3) or bottleneck (1×1, 3×3, 1×1) residual block."""

    def __init__(self, cin, width, stride, bottleneck):
        super().__init__()
        if bottleneck:
            cout = width * 4
            convs = [ConvBn(cin, width, 1, 1), ConvBn(width, width, 3, stride),
                     ConvBn(width, cout, 1, 1)]
        else:
            cout = width
            convs = [ConvBn(cin, width, 3, stride), ConvBn(width, width, 3, 1)]
        self.convs = nn.ModuleList(convs)
        self.downsample = ConvBn(cin, cout, 1, stride) if stride != 1 or cin != cout else None
        self.cout = cout

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        y = x
        for i, conv in enumerate(self.convs):
            y = conv(y)
            if i < len(self.convs) - 1:
                y = F.relu(y)
        return F.relu(y + identity)


class ResNet(nn.Module):
    """pvmap `backbone::ResNet`: the 7×7 stride-2 stem, a 3×3 stride-2 max pool, four layers."""

    def __init__(self, blocks, bottleneck):
        super().__init__()
        self.stem = ConvBn(3, 64, 7, 2)
        layers, cin = [], 64
        for i, (width, n) in enumerate(zip([64, 128, 256, 512], blocks)):
            layer = []
            for b in range(n):
                block = Block(cin, width, 2 if i > 0 and b == 0 else 1, bottleneck)
                cin = block.cout
                layer.append(block)
            layers.append(nn.ModuleList(layer))
        self.layers = nn.ModuleList(layers)

    def forward(self, x):
        x = F.max_pool2d(F.relu(self.stem(x)), 3, stride=2, padding=1)
        out = []
        for layer in self.layers:
            for block in layer:
                x = block(x)
            out.append(x)
        return tuple(out)


TRUNKS = {
    # name: (constructor, pool2..pool5 channels)
    "vgg16": (lambda: Vgg([64, 128, 256, 512, 512], [2, 2, 3, 3, 3], False), [128, 256, 512, 512]),
    "small": (lambda: Vgg([16, 32, 64, 96, 128], [1, 1, 2, 2, 2], True), [32, 64, 96, 128]),
    "resnet18": (lambda: ResNet([2, 2, 2, 2], False), [64, 128, 256, 512]),
    "resnet34": (lambda: ResNet([3, 4, 6, 3], False), [64, 128, 256, 512]),
    "resnet101": (lambda: ResNet([3, 4, 23, 3], True), [256, 512, 1024, 2048]),
}


class SkipStack(nn.Module):
    def __init__(self, cin, width, classes):
        super().__init__()
        self.conv = ConvBnRelu(cin, width, 3)
        self.score = Score(width, classes)

    def forward(self, x):
        return self.score(self.conv(x))


def resize(x, size):
    if tuple(x.shape[2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


class PixelNet(nn.Module):
    """pvmap `pixelnet::PixelNet` and its FCN-style forward (PixelNet alone)."""

    def __init__(self, trunk="vgg16", classes=38, context_channels=512, context_kernel=5,
                 context_layers=6, skip_channels=256):
        super().__init__()
        make, (c2, c3, c4, c5) = TRUNKS[trunk]
        self.backbone = make()
        context, cin = [], c5
        for _ in range(context_layers):
            context.append(ConvBnRelu(cin, context_channels, context_kernel))
            cin = context_channels
        self.context = nn.ModuleList(context)
        self.context_scores = nn.ModuleList(
            [Score(context_channels, classes) for _ in range(context_layers)])
        self.skip2 = SkipStack(c2, skip_channels, classes)
        self.skip3 = SkipStack(c3, skip_channels, classes)
        self.skip4 = SkipStack(c4, skip_channels, classes)

    def forward(self, rgb):
        h, w = rgb.shape[2:]
        pool2, pool3, pool4, pool5 = self.backbone(rgb)
        y, context = pool5, None
        for layer, score in zip(self.context, self.context_scores):
            y = layer(y)
            s = score(y)
            context = s if context is None else context + s
        context = context / len(self.context)
        s4, s3, s2 = self.skip4(pool4), self.skip3(pool3), self.skip2(pool2)
        x = resize(context, s4.shape[2:]) + s4
        x = resize(x, s3.shape[2:]) + s3
        x = resize(x, s2.shape[2:]) + s2
        return resize(x, (h, w))


class PointMlp(nn.Module):
    """pvmap `layers::PointMlp`: a 1×1 convolution over points, batch norm, ReLU."""

    def __init__(self, cin, cout):
        super().__init__()
        self.conv = nn.Conv1d(cin, cout, 1)
        self.norm = nn.BatchNorm1d(cout)

    def forward(self, x):
        return F.relu(self.norm(self.conv(x)))


class VoxelNet(nn.Module):
    """pvmap `voxelnet::VoxelNet::point_scores` (defaults: the paper's widths)."""

    def __init__(self, classes=38, local=(64, 64), global_=(64, 128, 1024),
                 head=(512, 256, 128)):
        super().__init__()

        def chain(cin, widths):
            layers = []
            for w in widths:
                layers.append(PointMlp(cin, w))
                cin = w
            return nn.ModuleList(layers), cin

        self.local, c_local = chain(6, local)
        # `global` is a Python keyword: registered under pvmap's field name.
        glob, c_global = chain(c_local, global_)
        self.add_module("global", glob)
        self.head, c_head = chain(c_local + c_global, head)
        self.score = nn.Conv1d(c_head, classes, 1)

    def forward(self, points, valid):
        n = points.shape[2]
        local = points
        for layer in self.local:
            local = layer(local)
        g = local
        for layer in getattr(self, "global"):
            g = layer(g)
        sink = (valid - 1.0) * 1.0e4
        glob = (g + sink).amax(dim=2, keepdim=True).expand(-1, -1, n)
        y = torch.cat([local, glob], 1)
        for layer in self.head:
            y = layer(y)
        return self.score(y) * valid


def randomise(module, seed):
    """Kaiming-normal convolutions, small random biases and non-trivial batch-norm statistics,
    so that an equality check exercises every parameter (PyTorch's defaults leave running
    statistics at 0 and 1)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, (nn.Conv1d, nn.Conv2d)):
                fan_in = m.weight[0].numel()
                m.weight.copy_(torch.randn(m.weight.shape, generator=g) * (2.0 / fan_in) ** 0.5)
                if m.bias is not None:
                    m.bias.copy_(torch.randn(m.bias.shape, generator=g) * 0.05)
            elif isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
                c = m.num_features
                m.weight.copy_(1.0 + 0.1 * torch.randn(c, generator=g))
                m.bias.copy_(0.1 * torch.randn(c, generator=g))
                m.running_mean.copy_(0.1 * torch.randn(c, generator=g))
                m.running_var.copy_(0.5 + torch.rand(c, generator=g))
        # Residual branches start small (as torchvision's zero_init_residual, not quite zero),
        # so a deep ResNet's activations stay of order one instead of growing block by block.
        for m in module.modules():
            if isinstance(m, Block):
                m.convs[-1].norm.weight.mul_(0.1)
    return module.eval()
