//! GPU twins of the decoder stages (see issue: GPU decode).
