//! Encoding a [`TrajectoryBatch`] into a caller's buffer and decoding it back.
//!
//! The payload is the batch's columns, each one section at a [`SECTION_ALIGN`]-aligned
//! offset, padding zeroed, in [`SectionKind`] order; the layout is a pure function of (rows,
//! episodes, obs_dim, act_dim, total policy-name bytes), and decoders accept only that
//! canonical layout. The checksum is computed while copying, block by block, so each byte is
//! read from memory once on either side.

use std::mem::MaybeUninit;

use bytemuck::{Pod, Zeroable};
use rci_core::columns::ColumnMut;
use rci_core::{BatchError, ColumnRef, EpisodeMeta, STEP_COLUMNS, TrajectoryBatch, Width};
use xxhash_rust::xxh3::Xxh3;

use crate::WireError;
use crate::header::{
    BatchHeader, BatchIds, FORMAT_VERSION, HEADER_LEN, MAGIC, NUM_SECTIONS, SECTION_ALIGN, Section,
    SectionKind,
};

/// Copy and hash in blocks of this many bytes (a multiple of every element size): small
/// enough to stay in L1/L2 between the copy and the hash.
const BLOCK: usize = 64 * 1024;

/// One episode's fixed-size record in the [`SectionKind::Episodes`] section.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
pub struct MetaRecord {
    pub episode_id: u64,
    pub raw_len: u32,
    /// Valid when bit 0 of `flags` is set.
    pub true_first_unsafe: u32,
    /// Valid when bit 1 of `flags` is set.
    pub stop_index: u32,
    pub flags: u32,
    /// End of this episode's policy name in [`SectionKind::PolicyNames`] (its start is the
    /// previous record's end, or 0).
    pub policy_end: u32,
    pub reserved: u32,
}

const HAS_TRUE_FIRST_UNSAFE: u32 = 1;
const HAS_STOP_INDEX: u32 = 2;

/// Section table and payload size for a batch of the given shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub sections: [Section; NUM_SECTIONS],
    pub payload_len: usize,
}

fn overflow(what: &str) -> WireError {
    WireError::SizeOverflow(what.to_string())
}

impl Layout {
    /// The canonical layout; errors if any size overflows.
    pub fn new(
        rows: u64,
        episodes: u64,
        obs_dim: u32,
        act_dim: u32,
        policy_name_bytes: u64,
    ) -> Result<Self, WireError> {
        let mul = |a: u64, b: u64, what: &str| a.checked_mul(b).ok_or_else(|| overflow(what));
        // the per-row sections are rci-core's STEP_COLUMNS, in order (a test checks that
        // SectionKind lists them)
        let mut lens = [0u64; NUM_SECTIONS];
        for (len, spec) in lens.iter_mut().zip(STEP_COLUMNS) {
            let width = match spec.width {
                Width::One => 1,
                Width::Obs => u64::from(obs_dim),
                Width::Act => u64::from(act_dim),
            };
            let values = mul(rows, width, spec.name)?;
            *len = mul(values, spec.ty.size() as u64, spec.name)?;
        }
        let starts = episodes
            .checked_add(1)
            .and_then(|e| e.checked_mul(8))
            .ok_or_else(|| overflow("episode_starts"))?;
        let records = mul(episodes, size_of::<MetaRecord>() as u64, "episodes")?;
        let k = STEP_COLUMNS.len();
        lens[k..].copy_from_slice(&[starts, records, policy_name_bytes]);
        let mut sections = [Section::default(); NUM_SECTIONS];
        let mut cursor: u64 = 0;
        for (section, len) in sections.iter_mut().zip(lens) {
            let offset = cursor
                .checked_next_multiple_of(SECTION_ALIGN as u64)
                .ok_or_else(|| overflow("payload"))?;
            *section = Section { offset, len };
            cursor = offset.checked_add(len).ok_or_else(|| overflow("payload"))?;
        }
        let payload_len = usize::try_from(cursor).map_err(|_| overflow("payload"))?;
        Ok(Self {
            sections,
            payload_len,
        })
    }
}

/// Check that every column has the length its shape implies (the cheap part of
/// `TrajectoryBatch::validate`; the receiver runs the whole of it).
fn check_lengths(batch: &TrajectoryBatch) -> Result<(), WireError> {
    let n = batch.len();
    let col = |column: &'static str, got: usize, expected: usize| {
        if got == expected {
            Ok(())
        } else {
            Err(WireError::Batch(BatchError::ColumnLength {
                column,
                got,
                expected,
            }))
        }
    };
    for (spec, c) in batch.columns() {
        col(
            spec.name,
            c.len(),
            n * spec.width.of(batch.obs_dim, batch.act_dim),
        )?;
    }
    col(
        "episode_starts",
        batch.episode_starts.len(),
        batch.episodes.len() + 1,
    )?;
    Ok(())
}

fn plan(batch: &TrajectoryBatch) -> Result<Layout, WireError> {
    check_lengths(batch)?;
    let names: usize = batch.episodes.iter().map(|e| e.policy.len()).sum();
    if u32::try_from(names).is_err() {
        return Err(WireError::TooLarge(format!(
            "{names} bytes of policy names exceed u32"
        )));
    }
    let dim = |d: usize, what: &str| {
        u32::try_from(d).map_err(|_| WireError::TooLarge(format!("{what} {d} exceeds u32")))
    };
    Layout::new(
        batch.len() as u64,
        batch.episodes.len() as u64,
        dim(batch.obs_dim, "obs_dim")?,
        dim(batch.act_dim, "act_dim")?,
        names as u64,
    )
}

/// Bytes of payload [`encode_into`] writes for this batch.
pub fn encoded_len(batch: &TrajectoryBatch) -> Result<usize, WireError> {
    Ok(plan(batch)?.payload_len)
}

/// Somewhere bytes can be written: initialised or not.
trait Sink {
    fn sink_len(&self) -> usize;
    fn put(&mut self, at: usize, bytes: &[u8]);
}

impl Sink for [u8] {
    fn sink_len(&self) -> usize {
        self.len()
    }
    fn put(&mut self, at: usize, bytes: &[u8]) {
        self[at..at + bytes.len()].copy_from_slice(bytes);
    }
}

impl Sink for [MaybeUninit<u8>] {
    fn sink_len(&self) -> usize {
        self.len()
    }
    fn put(&mut self, at: usize, bytes: &[u8]) {
        self[at..at + bytes.len()].write_copy_of_slice(bytes);
    }
}

const ZEROS: [u8; SECTION_ALIGN] = [0; SECTION_ALIGN];

/// A column's bytes as the payload holds them (bools as one byte each, 0 or 1).
fn column_bytes(c: ColumnRef<'_>) -> &[u8] {
    match c {
        ColumnRef::F32(v) => bytemuck::cast_slice(v),
        ColumnRef::Bool(v) => bytemuck::cast_slice(v),
        ColumnRef::U32(v) => bytemuck::cast_slice(v),
    }
}

fn write_payload<S: Sink + ?Sized>(
    batch: &TrajectoryBatch,
    ids: BatchIds,
    layout: &Layout,
    out: &mut S,
) -> Result<BatchHeader, WireError> {
    if out.sink_len() != layout.payload_len {
        return Err(WireError::BufferSize {
            got: out.sink_len(),
            expected: layout.payload_len,
        });
    }
    let starts: Vec<u64> = batch.episode_starts.iter().map(|&s| s as u64).collect();
    let mut names = Vec::new();
    let records: Vec<MetaRecord> = batch
        .episodes
        .iter()
        .map(|e| {
            names.extend_from_slice(e.policy.as_bytes());
            MetaRecord {
                episode_id: e.episode_id,
                raw_len: e.raw_len,
                true_first_unsafe: e.true_first_unsafe.unwrap_or(0),
                stop_index: e.stop_index.unwrap_or(0),
                flags: e.true_first_unsafe.map_or(0, |_| HAS_TRUE_FIRST_UNSAFE)
                    | e.stop_index.map_or(0, |_| HAS_STOP_INDEX),
                // plan() checked the total fits u32
                policy_end: names.len() as u32,
                reserved: 0,
            }
        })
        .collect();
    let columns = batch.columns();
    let sources = columns.iter().map(|(_, c)| column_bytes(*c)).chain([
        bytemuck::cast_slice(&starts),
        bytemuck::cast_slice(&records),
        &names[..],
    ]);
    let mut hasher = Xxh3::new();
    let mut cursor = 0usize;
    for (section, source) in layout.sections.iter().zip(sources) {
        let offset = section.offset as usize;
        let pad = &ZEROS[..offset - cursor];
        out.put(cursor, pad);
        hasher.update(pad);
        debug_assert_eq!(source.len() as u64, section.len);
        let mut at = offset;
        for block in source.chunks(BLOCK) {
            out.put(at, block);
            hasher.update(block);
            at += block.len();
        }
        cursor = at;
    }
    debug_assert_eq!(cursor, layout.payload_len);
    Ok(BatchHeader {
        magic: MAGIC,
        version: FORMAT_VERSION,
        header_len: HEADER_LEN as u16,
        job_id: ids.job_id,
        sequence: ids.sequence,
        shard: ids.shard,
        flags: 0,
        rows: batch.len() as u64,
        episodes: batch.episodes.len() as u64,
        obs_dim: batch.obs_dim as u32,
        act_dim: batch.act_dim as u32,
        payload_len: layout.payload_len as u64,
        payload_checksum: hasher.digest(),
        header_checksum: 0,
        sections: layout.sections,
    }
    .sealed())
}

/// Encode into `out`, which must be exactly [`encoded_len`] bytes; returns the header.
/// Checks column lengths only; the full `validate` is the receiver's job.
pub fn encode_into(
    batch: &TrajectoryBatch,
    ids: BatchIds,
    out: &mut [u8],
) -> Result<BatchHeader, WireError> {
    let layout = plan(batch)?;
    write_payload(batch, ids, &layout, out)
}

/// Like [`encode_into`] for uninitialised memory (a shared-memory loan): on success every
/// byte of `out` has been written.
pub fn encode_into_uninit(
    batch: &TrajectoryBatch,
    ids: BatchIds,
    out: &mut [MaybeUninit<u8>],
) -> Result<BatchHeader, WireError> {
    let layout = plan(batch)?;
    write_payload(batch, ids, &layout, out)
}

/// Encode into a new vector (the gRPC path).
pub fn encode_to_vec(
    batch: &TrajectoryBatch,
    ids: BatchIds,
) -> Result<(BatchHeader, Vec<u8>), WireError> {
    let layout = plan(batch)?;
    // zeroed allocations come from calloc: large ones are fresh pages, not a memset pass
    let mut out = vec![0u8; layout.payload_len];
    let header = write_payload(batch, ids, &layout, out.as_mut_slice())?;
    Ok((header, out))
}

/// Check the header and that the payload has the canonical layout for its shape; returns it.
pub fn check_layout(header: &BatchHeader, payload: &[u8]) -> Result<Layout, WireError> {
    header.check()?;
    if header.obs_dim == 0 || header.act_dim == 0 {
        return Err(WireError::Batch(BatchError::Dims(format!(
            "obs_dim and act_dim must be positive, got {} and {}",
            header.obs_dim, header.act_dim
        ))));
    }
    let names = header.section(SectionKind::PolicyNames).len;
    let layout = Layout::new(
        header.rows,
        header.episodes,
        header.obs_dim,
        header.act_dim,
        names,
    )?;
    for kind in SectionKind::ALL {
        let (got, expected) = (header.section(kind), layout.sections[kind as usize]);
        if got != expected {
            return Err(WireError::SectionMismatch {
                section: kind.name(),
                got,
                expected,
            });
        }
    }
    if header.payload_len != layout.payload_len as u64 {
        return Err(WireError::PayloadLength {
            got: header.payload_len,
            expected: layout.payload_len as u64,
        });
    }
    if payload.len() != layout.payload_len {
        return Err(WireError::PayloadLength {
            got: payload.len() as u64,
            expected: layout.payload_len as u64,
        });
    }
    Ok(layout)
}

/// Reads sections in payload order, hashing every byte (padding too) as it goes.
struct Reader<'a> {
    payload: &'a [u8],
    pos: usize,
    hasher: Xxh3,
    /// A content error found before the checksum was known: reported only if it matches.
    deferred: Option<WireError>,
}

impl<'a> Reader<'a> {
    fn seek(&mut self, section: Section) -> &'a [u8] {
        let (offset, len) = (section.offset as usize, section.len as usize);
        self.hasher.update(&self.payload[self.pos..offset]);
        self.pos = offset + len;
        &self.payload[offset..offset + len]
    }

    fn pod<T: Pod>(&mut self, section: Section) -> Vec<T> {
        let bytes = self.seek(section);
        let mut out = Vec::with_capacity(bytes.len() / size_of::<T>());
        for block in bytes.chunks(BLOCK) {
            self.hasher.update(block);
            match bytemuck::try_cast_slice::<u8, T>(block) {
                Ok(values) => out.extend_from_slice(values),
                Err(_) => out.extend(
                    block
                        .chunks_exact(size_of::<T>())
                        .map(bytemuck::pod_read_unaligned::<T>),
                ),
            }
        }
        out
    }

    fn flags(&mut self, column: &'static str, section: Section) -> Vec<bool> {
        let bytes = self.seek(section);
        let mut out = Vec::with_capacity(bytes.len());
        for (b, block) in bytes.chunks(BLOCK).enumerate() {
            self.hasher.update(block);
            match bytemuck::checked::try_cast_slice::<u8, bool>(block) {
                Ok(values) => out.extend_from_slice(values),
                Err(_) => {
                    let (i, &value) = block
                        .iter()
                        .enumerate()
                        .find(|&(_, &v)| v > 1)
                        .expect("a byte that is not a bool");
                    self.deferred.get_or_insert(WireError::BadFlag {
                        column,
                        row: b * BLOCK + i,
                        value,
                    });
                    out.extend(block.iter().map(|&v| v == 1));
                }
            }
        }
        out
    }

    fn raw(&mut self, section: Section) -> &'a [u8] {
        let bytes = self.seek(section);
        self.hasher.update(bytes);
        bytes
    }

    fn finish(mut self, expected: u64) -> Result<(), WireError> {
        self.hasher.update(&self.payload[self.pos..]);
        let got = self.hasher.digest();
        if got != expected {
            return Err(WireError::PayloadChecksum { got, expected });
        }
        self.deferred.map_or(Ok(()), Err)
    }
}

fn episode_meta(records: &[u8], names: &[u8]) -> Result<Vec<EpisodeMeta>, WireError> {
    let bad = |index: usize, problem: String| WireError::EpisodeRecord { index, problem };
    let mut start = 0usize;
    let mut out = Vec::with_capacity(records.len() / size_of::<MetaRecord>());
    for (index, bytes) in records.chunks_exact(size_of::<MetaRecord>()).enumerate() {
        let r: MetaRecord = bytemuck::pod_read_unaligned(bytes);
        if r.flags & !(HAS_TRUE_FIRST_UNSAFE | HAS_STOP_INDEX) != 0 || r.reserved != 0 {
            return Err(bad(index, format!("unknown flags {:#x}", r.flags)));
        }
        let end = r.policy_end as usize;
        if end < start || end > names.len() {
            return Err(bad(
                index,
                format!(
                    "policy name ends at {end}, outside {start}..={}",
                    names.len()
                ),
            ));
        }
        let policy = std::str::from_utf8(&names[start..end])
            .map_err(|e| bad(index, format!("policy name is not UTF-8: {e}")))?;
        start = end;
        out.push(EpisodeMeta {
            episode_id: r.episode_id,
            policy: policy.to_string(),
            raw_len: r.raw_len,
            true_first_unsafe: (r.flags & HAS_TRUE_FIRST_UNSAFE != 0)
                .then_some(r.true_first_unsafe),
            stop_index: (r.flags & HAS_STOP_INDEX != 0).then_some(r.stop_index),
        });
    }
    if start != names.len() {
        return Err(WireError::EpisodeRecord {
            index: out.len().saturating_sub(1),
            problem: format!(
                "policy names end at {start} but the section holds {} bytes",
                names.len()
            ),
        });
    }
    Ok(out)
}

/// Decode and fully validate a batch: header, layout, checksum, flag bytes, episode records
/// and every `TrajectoryBatch` invariant.
pub fn decode(header: &BatchHeader, payload: &[u8]) -> Result<TrajectoryBatch, WireError> {
    check_layout(header, payload)?;
    let s = |kind: SectionKind| header.section(kind);
    let mut r = Reader {
        payload,
        pos: 0,
        hasher: Xxh3::new(),
        deferred: None,
    };
    let mut batch = TrajectoryBatch::new(header.obs_dim as usize, header.act_dim as usize);
    for (k, (spec, column)) in batch.columns_mut().into_iter().enumerate() {
        let section = header.sections[k];
        match column {
            ColumnMut::F32(v) => *v = r.pod::<f32>(section),
            ColumnMut::U32(v) => *v = r.pod::<u32>(section),
            ColumnMut::Bool(v) => *v = r.flags(spec.name, section),
        }
    }
    use SectionKind as K;
    let starts = r.pod::<u64>(s(K::EpisodeStarts));
    let records = r.raw(s(K::Episodes));
    let names = r.raw(s(K::PolicyNames));
    r.finish(header.payload_checksum)?;
    batch.episodes = episode_meta(records, names)?;
    batch.episode_starts = starts
        .iter()
        .map(|&x| usize::try_from(x))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|_| WireError::Batch(BatchError::EpisodeStarts("offset exceeds usize".into())))?;
    batch.validate()?;
    Ok(batch)
}

/// The payload checksum `decode` expects in `BatchHeader::payload_checksum`.
pub fn payload_checksum(payload: &[u8]) -> u64 {
    xxhash_rust::xxh3::xxh3_64(payload)
}

/// Check header, layout and checksum without building a batch (e.g. to forward bytes).
pub fn verify(header: &BatchHeader, payload: &[u8]) -> Result<(), WireError> {
    check_layout(header, payload)?;
    let got = payload_checksum(payload);
    if got != header.payload_checksum {
        return Err(WireError::PayloadChecksum {
            got,
            expected: header.payload_checksum,
        });
    }
    Ok(())
}
