"""Writes tests/data/torch/: a tiny PointNet-style network saved by PyTorch under its own
(foreign) parameter names, and an input with PyTorch's output, for tests/torch_import.rs.

    bench/.venv/bin/python bench/make_torch_fixture.py

The network is pvmap's VoxelNet (local [8], global [8, 16], head [16, 8], 5 classes) written
the way a PyTorch user would: Sequential(Conv1d, BatchNorm1d, ReLU) blocks named encoder /
globalfeat / decoder and a `classifier`; tests/data/torch/voxelnet_tiny_names.toml maps them.
"""

import os

import torch
import torch.nn as nn

torch.manual_seed(0)
OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "data", "torch")


def block(cin, cout):
    return nn.Sequential(nn.Conv1d(cin, cout, 1), nn.BatchNorm1d(cout), nn.ReLU())


class TinyPointNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder = nn.Sequential(block(6, 8))
        self.globalfeat = nn.Sequential(block(8, 8), block(8, 16))
        self.decoder = nn.Sequential(block(24, 16), block(16, 8))
        self.classifier = nn.Conv1d(8, 5, 1)

    def forward(self, points, valid):
        local = self.encoder(points)
        g = self.globalfeat(local)
        g = (g + (valid - 1.0) * 1.0e4).amax(dim=2, keepdim=True).expand(-1, -1, points.shape[2])
        return self.classifier(self.decoder(torch.cat([local, g], 1))) * valid


net = TinyPointNet()
with torch.no_grad():
    for m in net.modules():
        if isinstance(m, nn.BatchNorm1d):
            m.weight.uniform_(0.5, 1.5)
            m.bias.uniform_(-0.2, 0.2)
            m.running_mean.uniform_(-0.3, 0.3)
            m.running_var.uniform_(0.5, 2.0)
net.eval()
points = torch.randn(1, 6, 32)
valid = (torch.rand(1, 1, 32) > 0.2).float()
points = points * valid
with torch.no_grad():
    output = net(points, valid)
os.makedirs(OUT, exist_ok=True)
torch.save(net.state_dict(), os.path.join(OUT, "voxelnet_tiny.pt"))
torch.save({"points": points, "valid": valid, "output": output},
           os.path.join(OUT, "voxelnet_tiny_io.pt"))
print("wrote", OUT, "output sum", float(output.sum()))
