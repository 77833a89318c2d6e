//! A small open-addressing hash table from packed integer cell keys to `u32` indices, for the
//! per-frame work of aggregation and fusion.
//!
//! Integration looks up about 10⁵ keys a frame. A general map keyed by `[i32; 3]` hashes the
//! key as a 12-byte slice and was a third of the time of [`crate::observe`]; here a key is one
//! `u64` ([`pack`]: three 21-bit coordinates), hashed by one multiplication, and probed
//! linearly in a power-of-two table kept at most half full.

use crate::rounding;

/// Coordinates a packed key can hold: `[-LIMIT, LIMIT)` on each axis (about 21 km of 2 cm
/// cells, or 168 km of 8³ blocks of them).
pub(crate) const LIMIT: i32 = 1 << 20;

/// Packs three coordinates in `[-LIMIT, LIMIT)` into one key (never `u64::MAX`), or `None`
/// when one is out of range: the reference [`pack_floor`] is tested against.
#[cfg(test)]
fn pack(key: [i32; 3]) -> Option<u64> {
    let field = |k: i32| {
        let shifted = i64::from(k) + i64::from(LIMIT);
        (0..2 * i64::from(LIMIT))
            .contains(&shifted)
            .then_some(shifted as u64)
    };
    Some(field(key[0])? | field(key[1])? << 21 | field(key[2])? << 42)
}

/// `pack(⌊x⌋)` for coordinates with `|x| < LIMIT − 1` (the caller guarantees the range),
/// in float arithmetic only, so that a loop of it vectorises ([`crate::rounding`]).
#[inline(always)]
pub(crate) fn pack_floor(x: [f32; 3]) -> u64 {
    let field = |x: f32| {
        u64::from(rounding::small_integer(
            rounding::floor_small(x) + LIMIT as f32,
        ))
    };
    field(x[0]) | field(x[1]) << 21 | field(x[2]) << 42
}

/// The coordinates of a packed key.
#[inline]
pub(crate) fn unpack(key: u64) -> [i32; 3] {
    let field = |shift: u32| ((key >> shift) & 0x1F_FFFF) as i32 - LIMIT;
    [field(0), field(21), field(42)]
}

const EMPTY: u64 = u64::MAX;

/// Packed key → index, with linear probing.
#[derive(Debug, Clone)]
pub(crate) struct KeyTable {
    keys: Vec<u64>,
    values: Vec<u32>,
    len: usize,
    shift: u32,
}

impl Default for KeyTable {
    /// An empty table that holds no memory (it allocates on its first insert or reset).
    fn default() -> Self {
        Self {
            keys: Vec::new(),
            values: Vec::new(),
            len: 0,
            shift: 64,
        }
    }
}

impl KeyTable {
    /// A table that holds `expected` keys without growing.
    pub(crate) fn with_capacity(expected: usize) -> Self {
        let slots = (2 * expected.max(8)).next_power_of_two();
        Self {
            keys: vec![EMPTY; slots],
            values: vec![0; slots],
            len: 0,
            shift: 64 - slots.trailing_zeros(),
        }
    }

    /// Empties the table, keeping its memory when it holds `expected` keys without growing.
    pub(crate) fn reset(&mut self, expected: usize) {
        if self.keys.len() < 2 * expected.max(8) {
            *self = Self::with_capacity(expected);
        } else {
            self.keys.fill(EMPTY);
            self.len = 0;
        }
    }

    /// Heap bytes held.
    pub(crate) fn bytes(&self) -> usize {
        self.keys.capacity() * 8 + self.values.capacity() * 4
    }

    /// Keys held.
    #[cfg(test)]
    pub(crate) fn len(&self) -> usize {
        self.len
    }

    #[inline(always)]
    fn home(&self, key: u64) -> usize {
        (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> self.shift) as usize
    }

    /// The index of `key`, if present.
    #[cfg(test)]
    fn get(&self, key: u64) -> Option<u32> {
        if self.keys.is_empty() {
            return None;
        }
        let mask = self.keys.len() - 1;
        let mut at = self.home(key);
        loop {
            let k = self.keys[at];
            if k == key {
                return Some(self.values[at]);
            }
            if k == EMPTY {
                return None;
            }
            at = (at + 1) & mask;
        }
    }

    /// The index of `key`, inserting `make()` when absent.
    #[inline]
    pub(crate) fn get_or_insert_with(&mut self, key: u64, make: impl FnOnce() -> u32) -> u32 {
        debug_assert_ne!(key, EMPTY);
        if self.keys.is_empty() {
            *self = Self::with_capacity(8);
        }
        let mask = self.keys.len() - 1;
        let mut at = self.home(key);
        loop {
            let k = self.keys[at];
            if k == key {
                return self.values[at];
            }
            if k == EMPTY {
                break;
            }
            at = (at + 1) & mask;
        }
        let value = make();
        self.keys[at] = key;
        self.values[at] = value;
        self.len += 1;
        if 2 * self.len > self.keys.len() {
            self.grow();
        }
        value
    }

    fn grow(&mut self) {
        let mut bigger = Self::with_capacity(self.keys.len());
        for (&k, &v) in self.keys.iter().zip(&self.values) {
            if k != EMPTY {
                bigger.get_or_insert_with(k, || v);
            }
        }
        *self = bigger;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Packing round-trips at the limits and refuses coordinates outside them.
    #[test]
    fn pack_round_trips_and_refuses_out_of_range() {
        for key in [
            [0, 0, 0],
            [-1, 2, -3],
            [-LIMIT, LIMIT - 1, 17],
            [LIMIT - 1, -LIMIT, -LIMIT],
        ] {
            let packed = pack(key).unwrap();
            assert_ne!(packed, EMPTY);
            assert_eq!(unpack(packed), key);
        }
        assert_eq!(pack([LIMIT, 0, 0]), None);
        assert_eq!(pack([0, -LIMIT - 1, 0]), None);
        assert_eq!(pack([0, 0, i32::MIN]), None);
    }

    /// `pack_floor` equals `pack` of the floored coordinates over a sweep of values (both
    /// signs, integers, near the range's ends).
    #[test]
    fn pack_floor_is_pack_of_floor() {
        let mut x = -1000.0f32;
        while x < 1000.0 {
            for v in [
                x,
                -x,
                x + 0.5,
                x.floor(),
                (LIMIT - 2) as f32 + x.fract(),
                -(LIMIT - 2) as f32 - x.fract().abs(),
            ] {
                let key = [v, -v, v * 0.37];
                let floored = key.map(|c| c.floor() as i32);
                assert_eq!(Some(pack_floor(key)), pack(floored), "{key:?}");
            }
            x += 0.173;
        }
    }

    /// The table agrees with std's HashMap over a seeded stream of inserts and lookups that
    /// makes it grow several times.
    #[test]
    fn agrees_with_std_hash_map() {
        // From an empty default table, which allocates on its first insert.
        let mut table = KeyTable::default();
        assert_eq!(table.get(pack([0, 0, 0]).unwrap()), None);
        let mut reference = std::collections::HashMap::new();
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        for i in 0..20_000u32 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            // Small coordinates, so that keys repeat.
            let key = [
                (state % 61) as i32 - 30,
                ((state >> 8) % 61) as i32 - 30,
                ((state >> 16) % 7) as i32,
            ];
            let packed = pack(key).unwrap();
            let expected = *reference.entry(packed).or_insert(i);
            assert_eq!(table.get_or_insert_with(packed, || i), expected);
            assert_eq!(table.get(packed), Some(expected));
        }
        assert_eq!(table.len(), reference.len());
        assert_eq!(table.get(pack([1000, 0, 0]).unwrap()), None);
    }
}
