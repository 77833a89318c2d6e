//! The engine's workspace: its kernel choice and the image buffers it reuses.
//!
//! Every [`Image`](super::Image) made during a forward carries the workspace of the network
//! that made it (an `Arc`), so a layer's output comes from the same pool and runs the same
//! kernels as its input without an extra argument, and a dropped image gives its buffer back.

use std::sync::{Arc, Mutex};

use super::kernels::Kernels;

/// Free `f32` buffers, reused across layers and calls.
///
/// A fresh buffer of tens of megabytes comes from the operating system page by page: each
/// page is faulted in and zeroed by the kernel when first written. On PixelNet-VGG16 at
/// 512×512 that was a quarter of the engine's time on an Intel Xeon (perf: `clear_page_erms`
/// 17 %, page faults and cgroup accounting 7 %), since every 3×3 layer's output (up to 68 MB)
/// was a new allocation. A reused buffer is already mapped.
#[derive(Debug, Default)]
pub(super) struct BufferPool {
    free: Mutex<Vec<Vec<f32>>>,
}

impl BufferPool {
    /// Buffers kept at most (the shortest goes when one more comes back): PixelNet's forward
    /// holds about this many images and scratch buffers at once (input and output of a
    /// layer, the four pooled levels kept for the skips, two scratch buffers a thread), so
    /// the pool keeps about the forward's own peak.
    const KEEP: usize = 8;

    fn free(&self) -> std::sync::MutexGuard<'_, Vec<Vec<f32>>> {
        // A panic elsewhere while the lock was held leaves a list of plain buffers, still
        // valid: recover it instead of propagating the poison.
        self.free.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A buffer of `len` values whose contents are unspecified (stale values of earlier
    /// use, or zeros): for callers that write every value before reading it.
    pub(super) fn take(&self, len: usize) -> Vec<f32> {
        let picked = {
            let mut free = self.free();
            // By length, not capacity: a buffer at least `len` long is truncated, one shorter
            // would have its tail cleared (a memset of up to tens of megabytes).
            let best = free
                .iter()
                .enumerate()
                .filter(|(_, b)| b.len() >= len)
                .min_by_key(|(_, b)| b.len())
                .map(|(i, _)| i);
            best.map(|i| free.swap_remove(i))
        };
        match picked {
            Some(mut buf) => {
                buf.truncate(len);
                buf
            }
            None => vec![0.0; len],
        }
    }

    /// A buffer of `len` zeros.
    pub(super) fn take_zeroed(&self, len: usize) -> Vec<f32> {
        let mut buf = self.take(len);
        buf.fill(0.0);
        buf
    }

    /// Gives a buffer back for reuse.
    pub(super) fn give(&self, buf: Vec<f32>) {
        if buf.capacity() == 0 {
            return;
        }
        let mut free = self.free();
        free.push(buf);
        if free.len() > Self::KEEP {
            if let Some(i) = (0..free.len()).min_by_key(|&i| free[i].len()) {
                free.swap_remove(i);
            }
        }
    }

    /// Bytes held for reuse.
    pub(super) fn held_bytes(&self) -> usize {
        self.free()
            .iter()
            .map(|b| b.capacity() * std::mem::size_of::<f32>())
            .sum()
    }

    /// Frees every buffer held for reuse.
    pub(super) fn clear(&self) {
        self.free().clear();
    }
}

/// What the images of one network share: the buffer pool and the kernels.
#[derive(Debug, Default)]
pub(super) struct Workspace {
    pub(super) pool: BufferPool,
    pub(super) kernels: Kernels,
}

impl Workspace {
    pub(super) fn new(kernels: Kernels) -> Arc<Self> {
        Arc::new(Self {
            pool: BufferPool::default(),
            kernels,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pool_reuses_the_smallest_fitting_buffer_and_keeps_at_most_keep() {
        // Expect: the shortest buffer long enough is reused, zeroed on request, and at most
        // KEEP buffers (the longest) are held.
        let pool = BufferPool::default();
        let a = pool.take(1000);
        let b = pool.take(10);
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        pool.give(a);
        pool.give(b);
        // 8 values fit both; the 10-value buffer is the smaller fit.
        let c = pool.take(8);
        assert_eq!(c.as_ptr(), pb);
        assert_eq!(c.len(), 8);
        // 500 values fit only the 1000-value buffer, which comes back 500 long.
        let mut d = pool.take(500);
        assert_eq!(d.as_ptr(), pa);
        d.fill(3.0);
        pool.give(d);
        // Its 500 values are too few for 700 (a new buffer) but do for 400, zeroed on
        // request.
        let fresh = pool.take(700);
        assert_ne!(fresh.as_ptr(), pa);
        let e = pool.take_zeroed(400);
        assert_eq!(e.as_ptr(), pa);
        assert!(e.iter().all(|&v| v == 0.0));
        pool.clear();
        let given = BufferPool::KEEP + 2;
        for n in 1..=given {
            pool.give(vec![1.0; n * 100]);
        }
        // KEEP + 2 given, KEEP kept: the two smallest (100 and 200 values) went.
        let kept: usize = (3..=given).map(|n| n * 100 * 4).sum();
        assert_eq!(pool.held_bytes(), kept);
        pool.clear();
        assert_eq!(pool.held_bytes(), 0);
    }
}
