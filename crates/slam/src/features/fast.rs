//! FAST-9 corner detection and scoring.

/// FAST-9 in a region, testing only columns where `allow` (indexed by column) is true if it
/// is given; writes the scores (≥ 1) of corners into `scores`.
///
/// A branch-free first pass over each row (which the compiler vectorises) looks at the eight
/// even positions of the circle: any 9-arc holds four consecutive ones, so a pixel is a
/// candidate only if four circularly consecutive even positions are all brighter, or all
/// darker, than the centre by more than the threshold. Only candidates get the full test.
pub(super) fn fast_region(
    data: &[u8],
    width: usize,
    offsets: &[isize; 16],
    (x0, y0, x1, y1): (usize, usize, usize, usize),
    threshold: u8,
    scores: &mut [u8],
    allow: Option<&[bool]>,
) {
    let t = threshold.max(1);
    let ti = i16::from(t);
    let n = x1.saturating_sub(x0);
    let mut candidate = vec![0u8; n];
    let (mut hi, mut lo) = (vec![0u8; n], vec![0u8; n]);
    let (mut bright, mut dark) = (vec![0u8; n], vec![0u8; n]);
    // Even circle positions 0, 2, …, 14 as (dx, dy).
    let even: [(isize, isize); 8] = [
        (0, -3),
        (2, -2),
        (3, 0),
        (2, 2),
        (0, 3),
        (-2, 2),
        (-3, 0),
        (-2, -2),
    ];
    for y in y0..y1 {
        let centre_start = y * width + x0;
        let centre = &data[centre_start..centre_start + n];
        let ring: [&[u8]; 8] = even.map(|(dx, dy)| {
            let start = (centre_start as isize + dy * width as isize + dx) as usize;
            &data[start..start + n]
        });
        // Bit masks of the even positions brighter / darker than the centre, built one
        // position at a time (each pass is a plain vectorisable loop).
        for (h, &c) in hi.iter_mut().zip(centre) {
            *h = c.saturating_add(t);
        }
        for (l, &c) in lo.iter_mut().zip(centre) {
            *l = c.saturating_sub(t);
        }
        bright.iter_mut().for_each(|b| *b = 0);
        dark.iter_mut().for_each(|d| *d = 0);
        for (bit, r) in ring.iter().enumerate() {
            let flag = 1u8 << bit;
            for ((b, &v), &h) in bright.iter_mut().zip(&r[..n]).zip(&hi) {
                *b |= if v > h { flag } else { 0 };
            }
            for ((d, &v), &l) in dark.iter_mut().zip(&r[..n]).zip(&lo) {
                *d |= if v < l { flag } else { 0 };
            }
        }
        for ((c, &b), &d) in candidate.iter_mut().zip(&bright).zip(&dark) {
            let ab = b & b.rotate_right(1);
            let ad = d & d.rotate_right(1);
            *c = (ab & ab.rotate_right(2)) | (ad & ad.rotate_right(2));
        }
        for (k, &cand) in candidate.iter().enumerate() {
            if cand == 0 || allow.is_some_and(|a| !a[x0 + k]) {
                continue;
            }
            let i = centre_start + k;
            let p = i16::from(data[i]);
            let (hi, lo) = (p + ti, p - ti);
            let mut ring = [0i16; 16];
            let mut bright = 0u32;
            let mut dark = 0u32;
            for (q, r) in ring.iter_mut().enumerate() {
                let v = i16::from(data[(i as isize + offsets[q]) as usize]);
                *r = v - p;
                bright |= u32::from(v > hi) << q;
                dark |= u32::from(v < lo) << q;
            }
            if !has_arc9(bright) && !has_arc9(dark) {
                continue;
            }
            // Score: the largest threshold for which it is still a corner, i.e. the largest
            // over arcs of 9 of the smallest difference along the arc (sliding minima).
            let neg: [i16; 16] = ring.map(|v| -v);
            let best = arc9_max_min(&ring).max(arc9_max_min(&neg));
            scores[i] = best.clamp(1, 255) as u8;
        }
    }
}

/// The largest, over the 16 circular arcs of 9, of the smallest value on the arc.
#[inline]
pub(super) fn arc9_max_min(r: &[i16; 16]) -> i16 {
    let m2: [i16; 16] = std::array::from_fn(|k| r[k].min(r[(k + 1) & 15]));
    let m4: [i16; 16] = std::array::from_fn(|k| m2[k].min(m2[(k + 2) & 15]));
    let m8: [i16; 16] = std::array::from_fn(|k| m4[k].min(m4[(k + 4) & 15]));
    (0..16)
        .map(|k| m8[k].min(r[(k + 8) & 15]))
        .max()
        .unwrap_or(0)
}

/// Whether a 16-bit circular mask has 9 consecutive set bits.
#[inline]
pub(super) fn has_arc9(mask: u32) -> bool {
    let m = mask | (mask << 16);
    let a = m & (m >> 1);
    let b = a & (a >> 2);
    let c = b & (b >> 4);
    (c & (m >> 8)) != 0
}
