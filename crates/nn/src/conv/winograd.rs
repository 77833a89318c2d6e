//! Winograd convolutions (Lavin and Gray): the output in `m×m` tiles, each from an `n×n`
//! input tile (`n = m + r − 1`) as `Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A`, the products over input
//! channels done as `n²` GEMMs (faer). The matrices come from the Toom-Cook construction on
//! the points `0, 1, −1, 2, −2, …` and infinity.
//!
//! The input and output transforms run on `L` channels at a time (one vector), compiled for
//! each [`Isa`] choice: `L = 16` with FMA on AVX-512 where the channels come in 16s,
//! `L = 8` with FMA on AVX2 (and on AVX-512 otherwise), `L = 8` in plain Rust elsewhere.

use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use pvmap_core::cpu::Isa;

use super::padded::PaddedConv;
use crate::gemm::gemm;
use crate::Image;

/// Channels a vector of the portable and AVX2 transforms; convolutions whose channels are
/// not multiples of it take the direct path.
pub(super) const LANES: usize = 8;

/// Channels a vector of the AVX-512 transforms, where the channels come in multiples of it.
const WIDE_LANES: usize = 16;

/// Largest `n²` of a tile (`n ≤ 8`: `F(4×4, 3×3)` and `F(2×2, 5×5)` have `n = 6`, `F(2×2,
/// 7×7)` has 8).
const MAX_TILE: usize = 64;

/// Up to this many tiles a convolution runs in one pass: all input transforms, then the
/// `n²` GEMMs in parallel, then all output transforms (fewer tiles than this leave too little
/// work for bands of tile rows). Above it, bands of tile rows run in parallel, each
/// transform → GEMMs → transform, so the transforms are parallel too: at 1024 tiles (128²
/// images) the one pass left them on one thread (on an Intel Xeon, 2 threads: the three
/// 128² layers of VGG-16 took 40–64 ms each in one pass, 32–41 ms in bands).
const SINGLE_PASS_TILES: usize = 256;

/// Fewest tiles a block of the band mode holds.
const MIN_BLOCK_TILES: usize = 64;

/// A small dense matrix, row by row.
type Matrix = Vec<Vec<f64>>;

/// A Winograd `F(m×m, r×r)` convolution's transforms and transformed weights.
#[derive(Debug, Clone)]
pub(crate) struct Winograd {
    pub(super) m: usize,
    pub(super) n: usize,
    /// `Bᵀ` (n × n) as the non-zero `(column, value)` entries of each row.
    bt: Vec<Vec<(usize, f32)>>,
    /// `Aᵀ` (m × n), the same way.
    at: Vec<Vec<(usize, f32)>>,
    /// `U = G g Gᵀ` for each of the `n²` positions: `cin × cout` row-major.
    u: Vec<f32>,
}

/// The Toom-Cook matrices `Aᵀ` (m × n), `G` (n × r) and `Bᵀ` (n × n) of `F(m, r)`, so that the
/// correlation `y_i = Σ_k d_{i+k} g_k` is `Aᵀ [(G g) ⊙ (Bᵀ d)]`.
pub(super) fn toom_cook(m: usize, r: usize) -> [Matrix; 3] {
    let n = m + r - 1;
    let points: Vec<f64> = (0..n - 1)
        .map(|j| match j {
            0 => 0.0,
            j if j % 2 == 1 => j.div_ceil(2) as f64,
            j => -((j / 2) as f64),
        })
        .collect();
    // Polynomial coefficients (ascending) of Π_{l ≠ skip} (x − p_l).
    let product = |skip: Option<usize>| {
        let mut c = vec![1.0f64];
        for (l, &p) in points.iter().enumerate() {
            if Some(l) == skip {
                continue;
            }
            let mut next = vec![0.0; c.len() + 1];
            for (i, &v) in c.iter().enumerate() {
                next[i + 1] += v;
                next[i] -= p * v;
            }
            c = next;
        }
        c.resize(n, 0.0);
        c
    };
    let mut at = vec![vec![0.0; n]; m];
    for (i, row) in at.iter_mut().enumerate() {
        for (j, &p) in points.iter().enumerate() {
            row[j] = p.powi(i as i32);
        }
        row[n - 1] = if i == m - 1 { 1.0 } else { 0.0 };
    }
    let mut g = vec![vec![0.0; r]; n];
    for (j, &p) in points.iter().enumerate() {
        let f: f64 = points
            .iter()
            .enumerate()
            .filter(|&(l, _)| l != j)
            .map(|(_, &q)| p - q)
            .product();
        for (k, v) in g[j].iter_mut().enumerate() {
            *v = p.powi(k as i32) / f;
        }
    }
    g[n - 1][r - 1] = 1.0;
    let mut bt: Vec<Vec<f64>> = (0..n - 1).map(|j| product(Some(j))).collect();
    bt.push(product(None));
    [at, g, bt]
}

fn sparse(rows: &[Vec<f64>]) -> Vec<Vec<(usize, f32)>> {
    rows.iter()
        .map(|row| {
            row.iter()
                .enumerate()
                .filter(|(_, v)| **v != 0.0)
                .map(|(j, &v)| (j, v as f32))
                .collect()
        })
        .collect()
}

impl Winograd {
    /// From the direct path's weights of an `r×r` kernel (per kernel row `dy`,
    /// `(dx, ci) × co`).
    pub(super) fn new(m: usize, r: usize, cin: usize, cout: usize, rows: &[Vec<f32>]) -> Self {
        let n = m + r - 1;
        let [at, g, bt] = toom_cook(m, r);
        let mut u = vec![0.0f32; n * n * cin * cout];
        let mut tmp = vec![0.0f64; n * r];
        for co in 0..cout {
            for ci in 0..cin {
                let k = |dy: usize, dx: usize| f64::from(rows[dy][(dx * cin + ci) * cout + co]);
                // tmp = G k (n × r), then U = tmp Gᵀ (n × n).
                for a in 0..n {
                    for b in 0..r {
                        tmp[a * r + b] = (0..r).map(|c| g[a][c] * k(c, b)).sum();
                    }
                }
                for a in 0..n {
                    for b in 0..n {
                        let v: f64 = (0..r).map(|c| tmp[a * r + c] * g[b][c]).sum();
                        u[((a * n + b) * cin + ci) * cout + co] = v as f32;
                    }
                }
            }
        }
        Self {
            m,
            n,
            bt: sparse(&bt),
            at: sparse(&at),
            u,
        }
    }
}

/// `acc += c · y`, lane by lane; fused (one rounding) where the kernels have FMA.
#[inline(always)]
fn madd<const L: usize, const FMA: bool>(acc: &mut [f32; L], c: f32, y: &[f32; L]) {
    for (x, &y) in acc.iter_mut().zip(y) {
        *x = if FMA { c.mul_add(y, *x) } else { *x + c * y };
    }
}

/// `out = M d Mᵀ` (`k × k` vectors) for `M` of `k` sparse rows over `n` columns and `d` of
/// `n × n` vectors, both row-major.
#[inline(always)]
fn sandwich<const L: usize, const FMA: bool>(
    m: &[Vec<(usize, f32)>],
    n: usize,
    d: &[[f32; L]],
    out: &mut [[f32; L]],
) {
    let k = m.len();
    let mut t = [[0.0f32; L]; MAX_TILE];
    for (i, row) in m.iter().enumerate() {
        for col in 0..n {
            let mut acc = [0.0f32; L];
            for &(a, c) in row {
                madd::<L, FMA>(&mut acc, c, &d[a * n + col]);
            }
            t[i * n + col] = acc;
        }
    }
    for i in 0..k {
        for (j, row) in m.iter().enumerate() {
            let mut acc = [0.0f32; L];
            for &(b, c) in row {
                madd::<L, FMA>(&mut acc, c, &t[i * n + b]);
            }
            out[i * k + j] = acc;
        }
    }
}

/// The GEMMs' products for the output transform: `n² × tiles × cout` values, whose tile
/// `first` is the first tile transformed.
#[derive(Clone, Copy)]
struct Products<'a> {
    values: &'a [f32],
    tiles: usize,
    first: usize,
}

/// One convolution's transforms over a padded input image and into a padded output band.
struct Tiles<'a> {
    wg: &'a Winograd,
    /// The padded input image's values.
    x: &'a [f32],
    /// Padded width of input and output (the same padding).
    wp: usize,
    /// Offset of a tile's first input row and column in the padded image (`pad − r/2`).
    off: usize,
    pad: usize,
    tiles_x: usize,
    cin: usize,
    cout: usize,
    bias: &'a [f32],
    relu: bool,
}

impl Tiles<'_> {
    /// Tiles `first..first + count` (raster order) into `v`: `n² × count × cin`.
    #[inline(always)]
    fn input<const L: usize, const FMA: bool>(&self, first: usize, count: usize, v: &mut [f32]) {
        let (m, n) = (self.wg.m, self.wg.n);
        let nn = n * n;
        let (cin, wp, off) = (self.cin, self.wp, self.off);
        let mut d = [[0.0f32; L]; MAX_TILE];
        let mut o = [[0.0f32; L]; MAX_TILE];
        for tl in 0..count {
            let (ty, tx) = ((first + tl) / self.tiles_x, (first + tl) % self.tiles_x);
            for c0 in (0..cin).step_by(L) {
                for a in 0..n {
                    let row = ((ty * m + off + a) * wp + tx * m + off) * cin + c0;
                    for (b, lanes) in d[a * n..(a + 1) * n].iter_mut().enumerate() {
                        let i = row + b * cin;
                        lanes.copy_from_slice(&self.x[i..i + L]);
                    }
                }
                sandwich::<L, FMA>(&self.wg.bt, n, &d[..nn], &mut o[..nn]);
                for (xi, lanes) in o[..nn].iter().enumerate() {
                    let j = (xi * count + tl) * cin + c0;
                    v[j..j + L].copy_from_slice(lanes);
                }
            }
        }
    }

    /// Tiles `first..first + count` from `mm` (`n² × mm.tiles × cout`, tile `first` at
    /// `mm.first`) into `band`, the output rows from image row `row0` on (padded rows
    /// `row0 + pad`…, all columns), with the bias and the ReLU.
    #[inline(always)]
    fn output<const L: usize, const FMA: bool>(
        &self,
        first: usize,
        count: usize,
        mm: Products<'_>,
        band: &mut [f32],
        row0: usize,
    ) {
        let (m, n) = (self.wg.m, self.wg.n);
        let nn = n * n;
        let (cout, wp, pad) = (self.cout, self.wp, self.pad);
        let mut g = [[0.0f32; L]; MAX_TILE];
        let mut o = [[0.0f32; L]; MAX_TILE];
        for tl in 0..count {
            let (ty, tx) = ((first + tl) / self.tiles_x, (first + tl) % self.tiles_x);
            for c0 in (0..cout).step_by(L) {
                for (xi, lanes) in g[..nn].iter_mut().enumerate() {
                    let j = (xi * mm.tiles + mm.first + tl) * cout + c0;
                    lanes.copy_from_slice(&mm.values[j..j + L]);
                }
                sandwich::<L, FMA>(&self.wg.at, n, &g[..nn], &mut o[..m * m]);
                let mut bias = [0.0f32; L];
                bias.copy_from_slice(&self.bias[c0..c0 + L]);
                for a in 0..m {
                    for b in 0..m {
                        let i = ((ty * m + a - row0) * wp + tx * m + b + pad) * cout + c0;
                        let dst = band[i..i + L].iter_mut().zip(&o[a * m + b]).zip(&bias);
                        for ((dst, &v), &bias) in dst {
                            let y = v + bias;
                            *dst = if self.relu { y.max(0.0) } else { y };
                        }
                    }
                }
            }
        }
    }
}

/// The transforms compiled for x86-64's vector extensions. Each function is safe to call
/// only where the CPU has its features, which [`Isa::is_supported`] checks at run time.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Products, Tiles, LANES, WIDE_LANES};

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn input_avx2(t: &Tiles<'_>, first: usize, count: usize, v: &mut [f32]) {
        t.input::<LANES, true>(first, count, v);
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn output_avx2(
        t: &Tiles<'_>,
        first: usize,
        count: usize,
        mm: Products<'_>,
        band: &mut [f32],
        row0: usize,
    ) {
        t.output::<LANES, true>(first, count, mm, band, row0);
    }

    #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
    pub(super) fn input_avx512(t: &Tiles<'_>, first: usize, count: usize, v: &mut [f32]) {
        t.input::<WIDE_LANES, true>(first, count, v);
    }

    #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
    pub(super) fn output_avx512(
        t: &Tiles<'_>,
        first: usize,
        count: usize,
        mm: Products<'_>,
        band: &mut [f32],
        row0: usize,
    ) {
        t.output::<WIDE_LANES, true>(first, count, mm, band, row0);
    }
}

/// Which compiled transforms run: the kernels asked for where the CPU has them (checked here
/// again, so no caller can reach an instruction the CPU lacks), and the wide AVX-512 ones
/// only where both channel counts come in [`WIDE_LANES`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Path {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Path {
    fn choose(kernels: Isa, cin: usize, cout: usize) -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            let wide = cin.is_multiple_of(WIDE_LANES) && cout.is_multiple_of(WIDE_LANES);
            if kernels == Isa::Avx512 && wide && Isa::Avx512.is_supported() {
                return Path::Avx512;
            }
            if matches!(kernels, Isa::Avx512 | Isa::Avx2Fma) && Isa::Avx2Fma.is_supported() {
                return Path::Avx2;
            }
        }
        let _ = (kernels, cin, cout);
        Path::Portable
    }
}

impl Tiles<'_> {
    #[allow(unsafe_code)]
    fn input_on(&self, path: Path, first: usize, count: usize, v: &mut [f32]) {
        match path {
            // SAFETY: `Path::choose` returns these only where `is_x86_feature_detected!`
            // reported every feature the function is compiled with.
            #[cfg(target_arch = "x86_64")]
            Path::Avx512 => unsafe { x86::input_avx512(self, first, count, v) },
            #[cfg(target_arch = "x86_64")]
            Path::Avx2 => unsafe { x86::input_avx2(self, first, count, v) },
            Path::Portable => self.input::<LANES, false>(first, count, v),
        }
    }

    #[allow(unsafe_code)]
    fn output_on(
        &self,
        path: Path,
        first: usize,
        count: usize,
        mm: Products<'_>,
        band: &mut [f32],
        row0: usize,
    ) {
        match path {
            // SAFETY: as in `input_on`.
            #[cfg(target_arch = "x86_64")]
            Path::Avx512 => unsafe { x86::output_avx512(self, first, count, mm, band, row0) },
            #[cfg(target_arch = "x86_64")]
            Path::Avx2 => unsafe { x86::output_avx2(self, first, count, mm, band, row0) },
            Path::Portable => self.output::<LANES, false>(first, count, mm, band, row0),
        }
    }
}

impl PaddedConv {
    /// The convolution by Winograd's algorithm (`h`, `w` multiples of `m`, channels of
    /// [`LANES`]); the same layout and result as the direct forward, on the image's kernels.
    pub(super) fn forward_winograd(&self, wg: &Winograd, x: &Image) -> Image {
        let (m, nn) = (wg.m, wg.n * wg.n);
        let (cin, cout, pad) = (self.cin, self.cout, x.pad);
        let wp = x.padded_width();
        let (tiles_y, tiles_x) = (x.h / m, x.w / m);
        let mut out = x.bordered(x.h, x.w, cout, pad);
        let job = Tiles {
            wg,
            x: &x.data,
            wp,
            off: pad - self.kernel / 2,
            pad,
            tiles_x,
            cin,
            cout,
            bias: &self.bias,
            relu: self.relu,
        };
        let path = Path::choose(x.isa(), cin, cout);
        // Position xi's GEMM over `count` tiles whose transformed inputs are rows of `v` from
        // `start` on, `stride` values apart: `mm (count × cout) = V_xi (count × cin) · U_xi`.
        let gemm =
            |xi: usize, count: usize, v: &[f32], start: usize, stride: usize, mm: &mut [f32]| {
                let len = (count - 1) * stride + cin;
                gemm(
                    MatMut::from_row_major_slice_mut(mm, count, cout),
                    Accum::Replace,
                    MatRef::from_row_major_slice_with_stride(
                        &v[start..start + len],
                        count,
                        cin,
                        stride,
                    ),
                    MatRef::from_row_major_slice(
                        &wg.u[xi * cin * cout..(xi + 1) * cin * cout],
                        cin,
                        cout,
                    ),
                    Par::Seq,
                );
            };
        let threads = rayon::current_num_threads().max(1);
        let region = &mut out.data[pad * wp * cout..(pad + x.h) * wp * cout];
        let tiles = tiles_y * tiles_x;
        if tiles <= SINGLE_PASS_TILES || tiles_y < 2 * threads {
            // Few tiles: the input transforms in parallel over tiles (each tile's n² × cin
            // values together), the n² GEMMs in parallel over positions (reading every
            // tile's row of a position, nn·cin values apart), the output transforms in
            // parallel over tile rows.
            let mut v = x.take(tiles * nn * cin);
            let mut mm = x.take(nn * tiles * cout);
            v.par_chunks_mut(nn * cin)
                .enumerate()
                .for_each(|(t, chunk)| job.input_on(path, t, 1, chunk));
            mm.par_chunks_mut(tiles * cout)
                .enumerate()
                .for_each(|(xi, chunk)| gemm(xi, tiles, &v, xi * cin, nn * cin, chunk));
            region
                .par_chunks_mut(m * wp * cout)
                .enumerate()
                .for_each(|(ty, band)| {
                    let products = Products {
                        values: &mm,
                        tiles,
                        first: ty * tiles_x,
                    };
                    job.output_on(path, ty * tiles_x, tiles_x, products, band, ty * m);
                });
            x.give(v);
            x.give(mm);
        } else {
            // Bands of tile rows in parallel, each in blocks of tiles that stay in cache.
            let rows_per_band = (tiles_y / (4 * threads)).max(1);
            // Blocks of about 2 MiB of transformed tiles, but at least MIN_BLOCK_TILES tiles:
            // each block's n² GEMMs read all of U (n²·cin·cout values, 9 MiB at 256
            // channels), so a block of 16 tiles (the 2 MiB rule at 512 channels) re-read it
            // for every 16 tiles.
            let block = (524_288 / (nn * (cin + cout))).clamp(MIN_BLOCK_TILES, 512);
            region
                .par_chunks_mut(rows_per_band * m * wp * cout)
                .enumerate()
                .for_each(|(b, band)| {
                    let ty0 = b * rows_per_band;
                    let ty1 = (ty0 + rows_per_band).min(tiles_y);
                    let (start, end) = (ty0 * tiles_x, ty1 * tiles_x);
                    let mut v = x.take(nn * block * cin);
                    let mut mm = x.take(nn * block * cout);
                    for first in (start..end).step_by(block) {
                        let count = block.min(end - first);
                        job.input_on(path, first, count, &mut v);
                        for (xi, chunk) in mm.chunks_exact_mut(count * cout).take(nn).enumerate() {
                            gemm(xi, count, &v, xi * count * cin, cin, chunk);
                        }
                        let products = Products {
                            values: &mm,
                            tiles: count,
                            first: 0,
                        };
                        job.output_on(path, first, count, products, band, ty0 * m);
                    }
                    x.give(v);
                    x.give(mm);
                });
        }
        out
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn toom_cook_matrices_compute_the_correlation() {
        // Expect: Aᵀ[(G g) ⊙ (Bᵀ d)] equals y_i = Σ_k d_(i+k) g_k for F(2,3), F(4,3), F(2,5).
        for (m, r) in [(2, 3), (4, 3), (2, 5)] {
            let n = m + r - 1;
            let [at, g, bt] = toom_cook(m, r);
            let d: Vec<f64> = (0..n)
                .map(|i| ((i * 7 + 3) % 11) as f64 / 5.0 - 1.0)
                .collect();
            let k: Vec<f64> = (0..r)
                .map(|i| ((i * 5 + 2) % 7) as f64 / 3.0 - 1.0)
                .collect();
            let gk: Vec<f64> = g
                .iter()
                .map(|row| row.iter().zip(&k).map(|(a, b)| a * b).sum())
                .collect();
            let bd: Vec<f64> = bt
                .iter()
                .map(|row| row.iter().zip(&d).map(|(a, b)| a * b).sum())
                .collect();
            for (i, row) in at.iter().enumerate() {
                let y: f64 = row.iter().enumerate().map(|(j, a)| a * gk[j] * bd[j]).sum();
                let expected: f64 = (0..r).map(|t| d[i + t] * k[t]).sum();
                assert!(
                    (y - expected).abs() < 1e-12,
                    "F({m},{r}) output {i}: {y} vs {expected}"
                );
            }
        }
    }

    #[test]
    fn each_path_runs_only_where_the_cpu_has_it() {
        // Asking for kernels the CPU lacks falls back to ones it has.
        for k in Isa::ALL {
            let p = Path::choose(k, 64, 64);
            #[cfg(target_arch = "x86_64")]
            {
                if p == Path::Avx512 {
                    assert!(Isa::Avx512.is_supported());
                }
                if p == Path::Avx2 {
                    assert!(Isa::Avx2Fma.is_supported());
                }
            }
            if k == Isa::Portable {
                assert_eq!(p, Path::Portable);
            }
        }
        // 8 channels are not a wide vector: never the 16-lane transforms.
        #[cfg(target_arch = "x86_64")]
        assert_ne!(Path::choose(Isa::Avx512, 8, 64), Path::Avx512);
    }
}
