//! The iceoryx2 user header: the wire header in a form iceoryx2 accepts.

use iceoryx2::prelude::ZeroCopySend;
use rci_wire::{BatchHeader, HEADER_LEN};

const WORDS: usize = HEADER_LEN / 8;

/// [`BatchHeader`]'s bytes as `u64` words. `rci-wire` must not depend on iceoryx2, so the
/// wire header cannot derive `ZeroCopySend` itself; this wrapper derives it (an array of
/// `u64` is `ZeroCopySend`) and converts with `bytemuck`, without `unsafe`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("RciBatchHeaderV1")]
#[repr(C)]
pub struct ShmHeader {
    words: [u64; WORDS],
}

const _: () = assert!(WORDS * 8 == HEADER_LEN);

// iceoryx2 requires Default for a slice publisher's user header (std has no Default for
// arrays over 32 elements).
impl Default for ShmHeader {
    fn default() -> Self {
        Self { words: [0; WORDS] }
    }
}

impl From<BatchHeader> for ShmHeader {
    fn from(header: BatchHeader) -> Self {
        Self {
            words: bytemuck::cast(header),
        }
    }
}

impl ShmHeader {
    pub fn batch_header(&self) -> BatchHeader {
        bytemuck::cast(self.words)
    }
}
