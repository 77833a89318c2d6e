//! Truncated CNN trunks for PixelNet: VGG-16 and ResNet-18/34/101 truncated after pool5 (the
//! paper's VGG-16 and ResNet-101, plus ResNet-18/34), and a small VGG-style trunk for CPU use
//! (an addition, not in the paper).
//!
//! Every trunk returns its features after "pool2", "pool3", "pool4" and "pool5", at strides 4, 8,
//! 16 and 32 of the input: for VGG the outputs of those pooling layers, for ResNet the outputs of
//! `layer1` (after the stem's max pool) to `layer4`.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// Which trunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BackboneKind {
    /// VGG-16 (13 convolutions without batch norm, as torchvision's `vgg16`).
    Vgg16,
    /// ResNet-18 (basic blocks 2-2-2-2).
    ResNet18,
    /// ResNet-34 (basic blocks 3-4-6-3).
    ResNet34,
    /// ResNet-101 (bottleneck blocks 3-4-23-3).
    ResNet101,
    /// A small VGG-style trunk with batch norm (widths 16-32-64-96-128, 8 convolutions): about
    /// 0.4 M parameters, for training and running on a CPU. Not in the paper.
    Small,
}

impl BackboneKind {
    /// Parses `vgg16`, `resnet18`, `resnet34`, `resnet101` or `small`.
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "vgg16" => Some(Self::Vgg16),
            "resnet18" => Some(Self::ResNet18),
            "resnet34" => Some(Self::ResNet34),
            "resnet101" => Some(Self::ResNet101),
            "small" => Some(Self::Small),
            _ => None,
        }
    }

    /// Channels of the pool2 … pool5 features.
    pub fn channels(&self) -> [usize; 4] {
        match self {
            Self::Vgg16 => [128, 256, 512, 512],
            Self::ResNet18 | Self::ResNet34 => [64, 128, 256, 512],
            Self::ResNet101 => [256, 512, 1024, 2048],
            Self::Small => [32, 64, 96, 128],
        }
    }
}

/// Features at strides 4, 8, 16 and 32.
#[derive(Debug, Clone)]
pub struct Pyramid {
    /// After pool2 (stride 4).
    pub pool2: Tensor<4>,
    /// After pool3 (stride 8).
    pub pool3: Tensor<4>,
    /// After pool4 (stride 16).
    pub pool4: Tensor<4>,
    /// After pool5 (stride 32).
    pub pool5: Tensor<4>,
}

/// A 3×3 convolution with optional batch norm, then ReLU.
#[derive(Module, Debug)]
pub(crate) struct Conv3 {
    pub(crate) conv: Conv2d,
    pub(crate) norm: Option<BatchNorm>,
}

impl Conv3 {
    fn new(cin: usize, cout: usize, batch_norm: bool, device: &Device) -> Self {
        Self {
            conv: Conv2dConfig::new([cin, cout], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device),
            norm: batch_norm.then(|| BatchNormConfig::new(cout).init(device)),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self.conv.forward(x);
        relu(match &self.norm {
            Some(n) => n.forward(y),
            None => y,
        })
    }
}

/// A VGG-style trunk: five stages of 3×3 convolutions, each followed by a 2×2 max pool.
#[derive(Module, Debug)]
pub struct Vgg {
    pub(crate) stages: Vec<Vec<Conv3>>,
    pool: MaxPool2d,
}

impl Vgg {
    fn new(widths: [usize; 5], convs: [usize; 5], batch_norm: bool, device: &Device) -> Self {
        let mut cin = 3;
        let stages = widths
            .iter()
            .zip(convs)
            .map(|(&w, n)| {
                (0..n)
                    .map(|_| {
                        let c = Conv3::new(cin, w, batch_norm, device);
                        cin = w;
                        c
                    })
                    .collect()
            })
            .collect();
        Self {
            stages,
            pool: MaxPool2dConfig::new([2, 2]).init(),
        }
    }

    /// Stage `i` (its convolutions, then the pool); stages are built five, always.
    fn stage(&self, i: usize, x: Tensor<4>) -> Tensor<4> {
        let mut y = x;
        for conv in self.stages.get(i).into_iter().flatten() {
            y = conv.forward(y);
        }
        self.pool.forward(y)
    }

    fn forward(&self, x: Tensor<4>) -> Pyramid {
        let pool2 = self.stage(1, self.stage(0, x));
        let pool3 = self.stage(2, pool2.clone());
        let pool4 = self.stage(3, pool3.clone());
        let pool5 = self.stage(4, pool4.clone());
        Pyramid {
            pool2,
            pool3,
            pool4,
            pool5,
        }
    }
}

/// A convolution with batch norm (no activation), for ResNet blocks.
#[derive(Module, Debug)]
pub(crate) struct ConvBn {
    pub(crate) conv: Conv2d,
    pub(crate) norm: BatchNorm,
}

impl ConvBn {
    fn new(cin: usize, cout: usize, kernel: usize, stride: usize, device: &Device) -> Self {
        let p = kernel / 2;
        Self {
            conv: Conv2dConfig::new([cin, cout], [kernel, kernel])
                .with_stride([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
                .with_bias(false)
                .init(device),
            norm: BatchNormConfig::new(cout).init(device),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.norm.forward(self.conv.forward(x))
    }
}

/// A residual block: basic (two 3×3) or bottleneck (1×1, 3×3, 1×1 with 4× expansion).
#[derive(Module, Debug)]
pub(crate) struct Block {
    pub(crate) convs: Vec<ConvBn>,
    pub(crate) downsample: Option<ConvBn>,
}

impl Block {
    fn new(cin: usize, width: usize, stride: usize, bottleneck: bool, device: &Device) -> Self {
        let (convs, cout) = if bottleneck {
            let cout = width * 4;
            (
                vec![
                    ConvBn::new(cin, width, 1, 1, device),
                    ConvBn::new(width, width, 3, stride, device),
                    ConvBn::new(width, cout, 1, 1, device),
                ],
                cout,
            )
        } else {
            (
                vec![
                    ConvBn::new(cin, width, 3, stride, device),
                    ConvBn::new(width, width, 3, 1, device),
                ],
                width,
            )
        };
        let downsample =
            (stride != 1 || cin != cout).then(|| ConvBn::new(cin, cout, 1, stride, device));
        Self { convs, downsample }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = match &self.downsample {
            Some(d) => d.forward(x.clone()),
            None => x.clone(),
        };
        let last = self.convs.len().saturating_sub(1);
        let mut y = x;
        for (i, c) in self.convs.iter().enumerate() {
            y = c.forward(y);
            if i < last {
                y = relu(y);
            }
        }
        relu(y + identity)
    }
}

/// A ResNet trunk without its classifier.
#[derive(Module, Debug)]
pub struct ResNet {
    pub(crate) stem: ConvBn,
    pool: MaxPool2d,
    pub(crate) layers: Vec<Vec<Block>>,
}

impl ResNet {
    fn new(blocks: [usize; 4], bottleneck: bool, device: &Device) -> Self {
        let mut cin = 64;
        let layers = [64, 128, 256, 512]
            .iter()
            .zip(blocks)
            .enumerate()
            .map(|(i, (&width, n))| {
                (0..n)
                    .map(|b| {
                        let stride = if i > 0 && b == 0 { 2 } else { 1 };
                        let block = Block::new(cin, width, stride, bottleneck, device);
                        cin = if bottleneck { width * 4 } else { width };
                        block
                    })
                    .collect()
            })
            .collect();
        Self {
            stem: ConvBn::new(3, 64, 7, 2, device),
            pool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            layers,
        }
    }

    /// Layer `i`'s blocks; layers are built four, always.
    fn layer(&self, i: usize, x: Tensor<4>) -> Tensor<4> {
        let mut y = x;
        for block in self.layers.get(i).into_iter().flatten() {
            y = block.forward(y);
        }
        y
    }

    fn forward(&self, x: Tensor<4>) -> Pyramid {
        let stem = self.pool.forward(relu(self.stem.forward(x)));
        let pool2 = self.layer(0, stem);
        let pool3 = self.layer(1, pool2.clone());
        let pool4 = self.layer(2, pool3.clone());
        let pool5 = self.layer(3, pool4.clone());
        Pyramid {
            pool2,
            pool3,
            pool4,
            pool5,
        }
    }
}

/// A truncated trunk of any kind.
// One trunk exists per network; the size difference of the variants costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Backbone {
    /// VGG-16 or the small VGG-style trunk.
    Vgg(Vgg),
    /// A ResNet.
    ResNet(ResNet),
}

impl Backbone {
    /// A randomly initialised trunk of `kind`.
    pub fn new(kind: BackboneKind, device: &Device) -> Self {
        match kind {
            BackboneKind::Vgg16 => Self::Vgg(Vgg::new(
                [64, 128, 256, 512, 512],
                [2, 2, 3, 3, 3],
                false,
                device,
            )),
            BackboneKind::Small => Self::Vgg(Vgg::new(
                [16, 32, 64, 96, 128],
                [1, 1, 2, 2, 2],
                true,
                device,
            )),
            BackboneKind::ResNet18 => Self::ResNet(ResNet::new([2, 2, 2, 2], false, device)),
            BackboneKind::ResNet34 => Self::ResNet(ResNet::new([3, 4, 6, 3], false, device)),
            BackboneKind::ResNet101 => Self::ResNet(ResNet::new([3, 4, 23, 3], true, device)),
        }
    }

    /// # Shapes
    /// - `rgb`: `[batch, 3, h, w]` with `h`, `w` multiples of 32
    /// - output: features `[batch, channels()[k], h / 2^(k+2), w / 2^(k+2)]` for k = 0..4
    pub fn forward(&self, rgb: Tensor<4>) -> Pyramid {
        match self {
            Self::Vgg(v) => v.forward(rgb),
            Self::ResNet(r) => r.forward(rgb),
        }
    }
}
