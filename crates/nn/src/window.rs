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
}
