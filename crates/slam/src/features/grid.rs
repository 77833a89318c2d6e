//! Keypoints bucketed on a grid of the image, for guided matching.

use super::Keypoint;

/// Keypoint indices bucketed on a regular grid of the full-resolution image.
#[derive(Debug, Clone, Default)]
pub struct FeatureGrid {
    cell_px: f32,
    cols: usize,
    rows: usize,
    /// CSR: `starts[c]..starts[c + 1]` indexes `items` for cell `c`.
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl FeatureGrid {
    /// Cell size, pixels.
    const CELL_PX: f32 = 16.0;

    /// A grid over `width × height` holding `keypoints`.
    pub fn new(keypoints: &[Keypoint], width: usize, height: usize) -> Self {
        let cell_px = Self::CELL_PX;
        let cols = ((width as f32 / cell_px).ceil() as usize).max(1);
        let rows = ((height as f32 / cell_px).ceil() as usize).max(1);
        let cell_of = |k: &Keypoint| {
            let cx = ((k.x.max(0.0) / cell_px) as usize).min(cols - 1);
            let cy = ((k.y.max(0.0) / cell_px) as usize).min(rows - 1);
            cy * cols + cx
        };
        let mut counts = vec![0u32; cols * rows + 1];
        for k in keypoints {
            counts[cell_of(k) + 1] += 1;
        }
        for c in 1..counts.len() {
            counts[c] += counts[c - 1];
        }
        let starts = counts.clone();
        let mut fill = counts;
        let mut items = vec![0u32; keypoints.len()];
        for (i, k) in keypoints.iter().enumerate() {
            let c = cell_of(k);
            items[fill[c] as usize] = i as u32;
            fill[c] += 1;
        }
        Self {
            cell_px,
            cols,
            rows,
            starts,
            items,
        }
    }

    /// Calls `f` with every keypoint index within the square of half side `radius_px` about
    /// `(x, y)` (a superset of the disc; callers check distance if they need to).
    pub fn for_each_near(&self, x: f32, y: f32, radius_px: f32, mut f: impl FnMut(usize)) {
        if self.items.is_empty() || !(x.is_finite() && y.is_finite()) {
            return;
        }
        let c = self.cell_px;
        let lo_x = ((x - radius_px) / c).floor().max(0.0) as usize;
        let lo_y = ((y - radius_px) / c).floor().max(0.0) as usize;
        let hi_x = (((x + radius_px) / c).floor().max(0.0) as usize).min(self.cols - 1);
        let hi_y = (((y + radius_px) / c).floor().max(0.0) as usize).min(self.rows - 1);
        if lo_x > hi_x || lo_y > hi_y {
            return;
        }
        for cy in lo_y..=hi_y {
            for cx in lo_x..=hi_x {
                let cell = cy * self.cols + cx;
                let (s, e) = (self.starts[cell] as usize, self.starts[cell + 1] as usize);
                for &i in &self.items[s..e] {
                    f(i as usize);
                }
            }
        }
    }
}
