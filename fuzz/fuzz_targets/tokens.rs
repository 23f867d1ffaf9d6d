//! `TokenSet::from_bytes` on arbitrary bytes: an error or a token set, never a panic; a set it
//! accepts writes back to bytes that read as the same set, and small ones decode without panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use p2v_core::TokenSet;
use p2v_core::{DecodeOptions, Stages, decode::decode_with};

/// Largest token set and grid decoded per input: decoding allocates row tables of `O(r²)`.
const DECODE_MAX_TOKENS: usize = 4096;
const DECODE_MAX_RES: u32 = 64;

fuzz_target!(|data: &[u8]| {
    let Ok(set) = TokenSet::from_bytes(data) else { return };
    let bytes = set.to_bytes().expect("an accepted token set writes");
    assert_eq!(TokenSet::from_bytes(&bytes).expect("and reads back"), set);
    if set.len() <= DECODE_MAX_TOKENS && set.meta.r_max <= DECODE_MAX_RES {
        let _ = decode_with(&set, &DecodeOptions::default(), &mut Stages::default());
    }
});
