//! A fixed (unseeded) hasher for block indices: fast, and the same on every run.

use std::hash::{BuildHasherDefault, Hasher};

/// FxHash-style multiply–rotate hasher. Not DoS-resistant, which block keys do not need.
#[derive(Debug, Default, Clone, Copy)]
pub struct BlockHasher(u64);

const SEED: u64 = 0x51_7c_c1_b7_27_22_0a_95;

impl Hasher for BlockHasher {
    fn finish(&self) -> u64 {
        // The product's low bits depend only on the input's low bits, and the table indexes by
        // the low bits: bring the well-mixed high bits down (as rustc-hash 2 does).
        self.0.rotate_left(26)
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(u64::from(b));
        }
    }
    fn write_i32(&mut self, v: i32) {
        self.write_u64(u64::from(v as u32));
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(SEED);
    }
}

/// The map type every layer uses.
pub type BlockMap<K, V> = std::collections::HashMap<K, V, BuildHasherDefault<BlockHasher>>;
