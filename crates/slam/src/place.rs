//! Appearance-based place recognition over keyframes: a descriptor-voting index.
//!
//! Each 256-bit descriptor is cut into sixteen 16-bit words; the index maps (word position,
//! word value) to the keyframes holding it. A query votes for every keyframe sharing a word,
//! weighted by the word's inverse document frequency (words common to many keyframes say
//! little), and scores are normalised by the keyframe's descriptor count. Descriptors of the
//! same scene point differ in a few bits, so some of their words survive intact; unrelated
//! descriptors share a word only by chance. No vocabulary is trained, so the index works on any
//! sequence from its first keyframe, and adding a keyframe costs O(descriptors).

use rustc_hash::FxHashMap;

use crate::features::Descriptor;

/// Words per descriptor.
const WORDS: usize = 16;

/// The keyframe index.
#[derive(Debug, Clone, Default)]
pub struct PlaceIndex {
    postings: FxHashMap<u32, Vec<u32>>,
    sizes: Vec<u32>,
}

/// A ranked candidate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaceCandidate {
    /// Keyframe index (insertion order).
    pub keyframe: usize,
    /// Similarity score (higher is more similar; comparable within one query).
    pub score: f64,
}

#[inline]
fn words(d: &Descriptor) -> impl Iterator<Item = u32> + '_ {
    (0..WORDS).map(move |w| {
        let value = (d[w / 4] >> ((w % 4) * 16)) as u32 & 0xffff;
        ((w as u32) << 16) | value
    })
}

impl PlaceIndex {
    /// An empty index.
    pub fn new() -> Self {
        Self::default()
    }

    /// Keyframes indexed.
    pub fn len(&self) -> usize {
        self.sizes.len()
    }

    /// Whether no keyframe is indexed.
    pub fn is_empty(&self) -> bool {
        self.sizes.is_empty()
    }

    /// Adds a keyframe's descriptors; returns its index.
    pub fn add(&mut self, descriptors: &[Descriptor]) -> usize {
        let id = self.sizes.len() as u32;
        for d in descriptors {
            for word in words(d) {
                let list = self.postings.entry(word).or_default();
                if list.last() != Some(&id) {
                    list.push(id);
                }
            }
        }
        self.sizes.push(descriptors.len() as u32);
        id as usize
    }

    /// The `k` most similar keyframes for which `allow` is true, best first.
    pub fn query(
        &self,
        descriptors: &[Descriptor],
        k: usize,
        allow: impl Fn(usize) -> bool,
    ) -> Vec<PlaceCandidate> {
        let n = self.sizes.len();
        if n == 0 || k == 0 {
            return Vec::new();
        }
        let mut scores = vec![0.0f64; n];
        let ln_n = (n as f64 + 1.0).ln();
        for d in descriptors {
            for word in words(d) {
                if let Some(list) = self.postings.get(&word) {
                    let idf = ln_n - (list.len() as f64).ln();
                    if idf <= 0.0 {
                        continue;
                    }
                    for &kf in list {
                        scores[kf as usize] += idf;
                    }
                }
            }
        }
        let mut ranked: Vec<PlaceCandidate> = scores
            .iter()
            .enumerate()
            .filter(|&(i, &s)| s > 0.0 && allow(i))
            .map(|(i, &s)| PlaceCandidate {
                keyframe: i,
                score: s / f64::from(self.sizes[i].max(1)).sqrt(),
            })
            .collect();
        ranked.sort_by(|a, b| {
            b.score
                .total_cmp(&a.score)
                .then(a.keyframe.cmp(&b.keyframe))
        });
        ranked.truncate(k);
        ranked
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pvmap_core::rng::Rng;

    /// Among 50 random keyframes, a query made of noisy copies (12 bits flipped) of half of
    /// keyframe 17's descriptors ranks keyframe 17 first.
    #[test]
    fn finds_the_keyframe_a_query_came_from() {
        let mut rng = Rng::new(12);
        let mut index = PlaceIndex::new();
        let mut sets = Vec::new();
        for _ in 0..50 {
            let set: Vec<Descriptor> = (0..500)
                .map(|_| {
                    [
                        rng.next_u64(),
                        rng.next_u64(),
                        rng.next_u64(),
                        rng.next_u64(),
                    ]
                })
                .collect();
            index.add(&set);
            sets.push(set);
        }
        let query: Vec<Descriptor> = sets[17]
            .iter()
            .step_by(2)
            .map(|d| {
                let mut q = *d;
                for _ in 0..12 {
                    let b = rng.below(256);
                    q[b / 64] ^= 1 << (b % 64);
                }
                q
            })
            .collect();
        let ranked = index.query(&query, 3, |_| true);
        assert_eq!(ranked[0].keyframe, 17);
        assert!(ranked[0].score > 3.0 * ranked[1].score, "{ranked:?}");
        let excluded = index.query(&query, 3, |i| i != 17);
        assert!(excluded.iter().all(|c| c.keyframe != 17));
    }
}
