//! The engine's buffer pool, with its one rule, and the workspace a network's padded images
//! share (the pool and the instruction set).
//!
//! A fresh buffer of tens of megabytes comes from the operating system page by page: each page
//! is faulted in and zeroed by the kernel when first written. On PixelNet-VGG16 at 512×512 that
//! was a quarter of the engine's time on an Intel Xeon (perf: `clear_page_erms` 17 %, page
//! faults and cgroup accounting 7 %), since every 3×3 layer's output (up to 68 MB) was a new
//! allocation. A reused buffer is already mapped.
//!
//! **The rule** ([`BufferPool::pick`]): a request for `len` values takes, of the buffers held,
//! the shortest one already at least `len` long (truncated: nothing to clear); failing that the
//! one of smallest capacity that holds `len` (its tail zeroed, within pages already mapped);
//! failing that a new buffer. A buffer given back joins the pool; past the pool's `keep`
//! buffers the one of smallest capacity goes. The rule is generic over what is pooled
//! ([`Pooled`]) so that a plan's memory estimate replays it on sizes alone.

use std::sync::{Arc, Mutex, MutexGuard};

use pvmap_core::cpu::Isa;

/// What a [`BufferPool`] holds: a buffer, or (for estimates) just its sizes.
pub trait Pooled {
    /// Values in use.
    fn len_values(&self) -> usize;
    /// Values the allocation holds.
    fn capacity_values(&self) -> usize;
}

impl Pooled for Vec<f32> {
    fn len_values(&self) -> usize {
        self.len()
    }
    fn capacity_values(&self) -> usize {
        self.capacity()
    }
}

/// A buffer's sizes without the buffer, for replaying the pool's rule in estimates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Sizes {
    /// Values in use.
    pub len: usize,
    /// Values allocated.
    pub capacity: usize,
}

impl Pooled for Sizes {
    fn len_values(&self) -> usize {
        self.len
    }
    fn capacity_values(&self) -> usize {
        self.capacity
    }
}

/// Free buffers, reused across layers and calls (module doc: the rule).
#[derive(Debug)]
pub struct BufferPool<B = Vec<f32>> {
    free: Mutex<Vec<B>>,
    keep: usize,
}

impl<B> Default for BufferPool<B> {
    fn default() -> Self {
        Self::new(Self::KEEP)
    }
}

impl<B> BufferPool<B> {
    /// Buffers kept by default: PixelNet's forward holds about this many images and scratch
    /// buffers at once (input and output of a layer, the four pooled levels kept for the
    /// skips, two scratch buffers a thread).
    pub const KEEP: usize = 8;

    /// A pool that keeps at most `keep` buffers.
    pub fn new(keep: usize) -> Self {
        Self {
            free: Mutex::new(Vec::new()),
            keep,
        }
    }

    fn free(&self) -> MutexGuard<'_, Vec<B>> {
        // A panic elsewhere while the lock was held leaves a list of plain buffers, still
        // valid: recover it instead of propagating the poison.
        self.free.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Frees every buffer held for reuse.
    pub fn clear(&self) {
        self.free().clear();
    }
}

impl<B: Pooled> BufferPool<B> {
    /// The held buffer the rule picks for `len` values (module doc), removed from the pool.
    pub fn pick(&self, len: usize) -> Option<B> {
        let mut free = self.free();
        let long_enough = free
            .iter()
            .enumerate()
            .filter(|(_, b)| b.len_values() >= len)
            .min_by_key(|(_, b)| b.len_values())
            .map(|(i, _)| i);
        let best = long_enough.or_else(|| {
            free.iter()
                .enumerate()
                .filter(|(_, b)| b.capacity_values() >= len)
                .min_by_key(|(_, b)| b.capacity_values())
                .map(|(i, _)| i)
        });
        best.map(|i| free.swap_remove(i))
    }

    /// Gives a buffer back (past `keep` buffers, the one of smallest capacity goes).
    pub fn give(&self, buffer: B) {
        if buffer.capacity_values() == 0 {
            return;
        }
        let mut free = self.free();
        free.push(buffer);
        if free.len() > self.keep {
            if let Some(i) = (0..free.len()).min_by_key(|&i| free[i].capacity_values()) {
                free.swap_remove(i);
            }
        }
    }

    /// Values held for reuse (capacities).
    pub fn held_values(&self) -> usize {
        self.free().iter().map(Pooled::capacity_values).sum()
    }
}

impl BufferPool<Vec<f32>> {
    /// A buffer of `len` values whose contents are unspecified (stale values of earlier use,
    /// or zeros): for callers that write every value before reading it.
    pub fn take(&self, len: usize) -> Vec<f32> {
        fit(self.pick(len).unwrap_or_default(), len)
    }

    /// A buffer of `len` zeros.
    pub fn take_zeroed(&self, len: usize) -> Vec<f32> {
        let mut buf = self.take(len);
        buf.fill(0.0);
        buf
    }

    /// Bytes held for reuse.
    pub fn held_bytes(&self) -> usize {
        self.held_values() * std::mem::size_of::<f32>()
    }
}

impl BufferPool<Sizes> {
    /// What [`BufferPool::take`] would hand out for `len` values: a held buffer's sizes, or a
    /// new allocation of exactly `len`.
    pub fn take_sizes(&self, len: usize) -> Sizes {
        match self.pick(len) {
            Some(b) => Sizes {
                len,
                capacity: b.capacity,
            },
            None => Sizes { len, capacity: len },
        }
    }
}

/// `buffer` resized to `len`: truncated, or extended by zeros (within its capacity where it
/// has room). Every kernel writes each value of its output, so stale values are never read.
pub fn fit(mut buffer: Vec<f32>, len: usize) -> Vec<f32> {
    if buffer.len() >= len {
        buffer.truncate(len);
    } else {
        buffer.resize(len, 0.0);
    }
    buffer
}

/// What the padded images of one network share: the buffer pool and the instruction set of
/// the engine's own loops.
#[derive(Debug, Default)]
pub struct Workspace {
    /// The images' buffers.
    pub pool: BufferPool,
    /// The instruction set the engine's own loops run on.
    pub isa: Isa,
}

impl Workspace {
    /// A workspace whose loops run on `isa` (the caller checks [`Isa::is_supported`]; a choice
    /// the CPU lacks falls back to one it has where the loops dispatch).
    pub fn new(isa: Isa) -> Arc<Self> {
        Arc::new(Self {
            pool: BufferPool::default(),
            isa,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pool_reuses_by_the_rule_and_keeps_at_most_keep() {
        // Expect: the shortest buffer long enough is reused; failing that the smallest
        // capacity that holds the request (tail zeroed); at most `keep` buffers (the largest)
        // are held; sizes-only pools make the same picks.
        let pool = BufferPool::default();
        let a = pool.take(1000);
        let b = pool.take(10);
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        pool.give(a);
        pool.give(b);
        // 8 values fit both; the 10-value buffer is the shorter fit.
        let c = pool.take(8);
        assert_eq!(c.as_ptr(), pb);
        assert_eq!(c.len(), 8);
        // 500 values fit only the 1000-value buffer, which comes back 500 long.
        let mut d = pool.take(500);
        assert_eq!(d.as_ptr(), pa);
        d.fill(3.0);
        pool.give(d);
        pool.give(c);
        // 700 values: no buffer is that long, but the 1000-value allocation holds them; its
        // tail past the 500 values in use is zeroed.
        let e = pool.take(700);
        assert_eq!(e.as_ptr(), pa);
        assert!(e[..500].iter().all(|&v| v == 3.0) && e[500..].iter().all(|&v| v == 0.0));
        pool.give(e);
        let z = pool.take_zeroed(400);
        assert_eq!(z.as_ptr(), pa);
        assert!(z.iter().all(|&v| v == 0.0));
        pool.clear();
        let given = BufferPool::<Vec<f32>>::KEEP + 2;
        for n in 1..=given {
            pool.give(vec![1.0; n * 100]);
        }
        // KEEP + 2 given, KEEP kept: the two smallest (100 and 200 values) went.
        let kept: usize = (3..=given).map(|n| n * 100 * 4).sum();
        assert_eq!(pool.held_bytes(), kept);
        pool.clear();
        assert_eq!(pool.held_bytes(), 0);

        // The same sequence on sizes alone.
        let sizes = BufferPool::<Sizes>::default();
        sizes.give(Sizes {
            len: 1000,
            capacity: 1000,
        });
        sizes.give(Sizes {
            len: 10,
            capacity: 10,
        });
        assert_eq!(
            sizes.take_sizes(8),
            Sizes {
                len: 8,
                capacity: 10
            }
        );
        assert_eq!(
            sizes.take_sizes(2000),
            Sizes {
                len: 2000,
                capacity: 2000
            }
        );
        assert_eq!(sizes.held_values(), 1000);
    }
}
