//! Where a convolution or pool reads.

/// Where a convolution or pool reads: kernel, stride, dilation and padding per axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    /// Taps `[rows, columns]`.
    pub kernel: [usize; 2],
    /// Steps between outputs `[rows, columns]`.
    pub stride: [usize; 2],
    /// Steps between taps `[rows, columns]`.
    pub dilation: [usize; 2],
    /// Padding `[top, left]`.
    pub pad_begin: [usize; 2],
    /// Input size `[h, w]`.
    pub input: [usize; 2],
    /// Output size `[h, w]`.
    pub output: [usize; 2],
}

impl Window {
    /// The input coordinate of output `o`, tap `k`, on `axis` (`None` in the padding).
    #[inline]
    pub fn source(&self, axis: usize, o: usize, k: usize) -> Option<usize> {
        let i = (o * self.stride[axis] + k * self.dilation[axis]) as isize
            - self.pad_begin[axis] as isize;
        (i >= 0 && (i as usize) < self.input[axis]).then_some(i as usize)
    }

    /// Calls `f(tap, pixel)` for each tap of output `(oy, ox)` that falls inside the input, in
    /// row-major tap order: `tap = dy · kw + dx`, `pixel = iy · w + ix` (the input pixel it
    /// reads).
    #[inline(always)]
    pub fn for_each_tap(&self, oy: usize, ox: usize, mut f: impl FnMut(usize, usize)) {
        for dy in 0..self.kernel[0] {
            let Some(iy) = self.source(0, oy, dy) else {
                continue;
            };
            for dx in 0..self.kernel[1] {
                if let Some(ix) = self.source(1, ox, dx) {
                    f(dy * self.kernel[1] + dx, iy * self.input[1] + ix);
                }
            }
        }
    }
}
