//! The `.p2v` token file and its own metadata records (SPEC §5).
//!
//! This layer sits below the encoder and the decoder: it knows tensors, metadata and their
//! validation, never how tokens are made, so that no encoder option changes the file format.
//! Cost: reading and writing are linear in the tokens.

mod block_map;
mod records;
mod token;

pub use block_map::BlockMap;
pub use records::{
    AllocationRecord, Budget, BudgetRecord, Components, PivotRecord, PlaneRule, Score, SignMode,
    WatertightRecord,
};
pub use token::{FORMAT_VERSION, META_KEY, SourceInfo, TokenMeta, TokenSet};
