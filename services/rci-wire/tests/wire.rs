//! Round trips and rejection of corrupted, truncated or inconsistent input.

use proptest::prelude::*;
use rci_core::{BatchError, EpisodeMeta, TrajectoryBatch};
use rci_wire::testing::synthetic_batch;
use rci_wire::*;

const IDS: BatchIds = BatchIds {
    job_id: 42,
    shard: 3,
    sequence: 7,
};

fn encode(batch: &TrajectoryBatch) -> (BatchHeader, Vec<u8>) {
    encode_to_vec(batch, IDS).unwrap()
}

/// Re-seal a header after a payload edit, as a buggy (not a corrupting) sender would.
fn reseal(mut header: BatchHeader, payload: &[u8]) -> BatchHeader {
    header.payload_checksum = payload_checksum(payload);
    header.sealed()
}

fn arb_batch() -> impl Strategy<Value = TrajectoryBatch> {
    let episode = (
        1usize..12,
        any::<bool>(),
        0u32..5,
        any::<u64>(),
        "[a-z\u{e9}\u{4e2d}]{0,8}",
        prop::option::of(0u32..30),
    );
    (
        1usize..6,
        1usize..4,
        prop::collection::vec(episode, 0..6),
        any::<u64>(),
    )
        .prop_map(|(obs_dim, act_dim, episodes, seed)| {
            let mut b = TrajectoryBatch::new(obs_dim, act_dim);
            let mut x = seed;
            let mut f = move || {
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((x >> 33) as f32 / (1u64 << 31) as f32 - 0.5) * 1e3
            };
            for (len, stopped, extra, id, policy, tfu) in episodes {
                for t in 0..len {
                    let last = t + 1 == len;
                    b.observations.extend((0..obs_dim).map(|_| f()));
                    b.next_observations.extend((0..obs_dim).map(|_| f()));
                    b.actions.extend((0..act_dim).map(|_| f()));
                    b.rewards.push(f());
                    b.costs.push(f());
                    b.terminated.push(f() > 0.0);
                    b.truncated.push(f() > 0.0);
                    b.stopped.push(stopped && last);
                    b.gt_unsafe.push(f() > 0.0);
                    b.gt_margin.push(f());
                    b.step.push(t as u32);
                }
                b.episode_starts.push(b.rewards.len());
                b.episodes.push(EpisodeMeta {
                    episode_id: id,
                    policy,
                    raw_len: len as u32 + extra,
                    true_first_unsafe: tfu,
                    stop_index: stopped.then_some(len as u32 - 1),
                });
            }
            b
        })
}

proptest! {
    #[test]
    fn round_trip(batch in arb_batch()) {
        batch.validate().unwrap();
        let len = encoded_len(&batch).unwrap();
        let mut buf = vec![0xAA; len];
        let header = encode_into(&batch, IDS, &mut buf).unwrap();
        prop_assert_eq!(header.ids(), IDS);
        prop_assert_eq!(header.payload_len as usize, len);
        prop_assert_eq!(decode(&header, &buf).unwrap(), batch.clone());
        // the header survives its own byte form (the gRPC path)
        let again = BatchHeader::from_bytes(header.as_bytes()).unwrap();
        prop_assert_eq!(again, header);
        verify(&header, &buf).unwrap();
    }

    #[test]
    fn chunked_round_trip(batch in arb_batch(), max_chunk in 1usize..300) {
        let (header, payload) = encode(&batch);
        let mut r = Reassembler::new(header, max_chunk, 1 << 20).unwrap();
        let chunks: Vec<&[u8]> = split(&payload, max_chunk).unwrap().collect();
        prop_assert_eq!(chunks.len(), chunk_count(payload.len(), max_chunk));
        for (i, c) in chunks.iter().enumerate() {
            r.push(i as u64, c).unwrap();
        }
        prop_assert_eq!(r.finish().unwrap(), batch);
    }

    #[test]
    fn any_flipped_bit_is_rejected(batch in arb_batch(), pos in any::<prop::sample::Index>(), bit in 0u8..8) {
        let (header, mut payload) = encode(&batch);
        let i = pos.index(payload.len());
        payload[i] ^= 1 << bit;
        prop_assert!(decode(&header, &payload).is_err());
    }

    #[test]
    fn any_flipped_header_bit_is_rejected(batch in arb_batch(), pos in 0usize..HEADER_LEN, bit in 0u8..8) {
        let (header, payload) = encode(&batch);
        let mut bytes = header.as_bytes().to_vec();
        bytes[pos] ^= 1 << bit;
        prop_assert!(BatchHeader::from_bytes(&bytes).is_err());
        let h: BatchHeader = bytemuck::pod_read_unaligned(&bytes);
        prop_assert!(decode(&h, &payload).is_err());
    }
}

fn sample() -> TrajectoryBatch {
    synthetic_batch(3, 2, 4, 5, 9)
}

#[test]
fn empty_batch_round_trips() {
    let b = TrajectoryBatch::new(4, 2);
    let (h, p) = encode(&b);
    assert_eq!(decode(&h, &p).unwrap(), b);
}

#[test]
fn payloads_start_sections_aligned() {
    let (h, _) = encode(&sample());
    for kind in SectionKind::ALL {
        assert_eq!(h.section(kind).offset % SECTION_ALIGN as u64, 0, "{kind:?}");
    }
}

#[test]
fn truncated_or_padded_payload_is_rejected() {
    let (h, p) = encode(&sample());
    for cut in [0, 1, p.len() / 2, p.len() - 1] {
        let err = decode(&h, &p[..cut]).unwrap_err();
        assert_eq!(
            err,
            WireError::PayloadLength {
                got: cut as u64,
                expected: p.len() as u64
            }
        );
    }
    let mut longer = p.clone();
    longer.push(0);
    assert!(matches!(
        decode(&h, &longer),
        Err(WireError::PayloadLength { .. })
    ));
}

#[test]
fn header_errors_name_the_problem() {
    let (h, p) = encode(&sample());
    let cases: Vec<(BatchHeader, &str)> = vec![
        (BatchHeader { magic: 1, ..h }.sealed(), "bad magic"),
        (
            BatchHeader { version: 99, ..h }.sealed(),
            "format version 99",
        ),
        (
            BatchHeader {
                header_len: 10,
                ..h
            }
            .sealed(),
            "header has 10 bytes",
        ),
        (BatchHeader { job_id: 1, ..h }, "header checksum"),
        (
            BatchHeader {
                rows: h.rows + 1,
                ..h
            }
            .sealed(),
            "section `observations`",
        ),
        (
            BatchHeader { obs_dim: 0, ..h }.sealed(),
            "obs_dim and act_dim must be positive",
        ),
        (
            BatchHeader {
                act_dim: h.act_dim + 1,
                ..h
            }
            .sealed(),
            "section `actions`",
        ),
        (
            BatchHeader {
                episodes: h.episodes + 1,
                ..h
            }
            .sealed(),
            "section `episode_starts`",
        ),
        (
            BatchHeader {
                payload_len: 3,
                ..h
            }
            .sealed(),
            "payload has 3 bytes",
        ),
        (
            BatchHeader {
                payload_checksum: h.payload_checksum ^ 1,
                ..h
            }
            .sealed(),
            "payload checksum",
        ),
        (
            BatchHeader {
                rows: u64::MAX / 2,
                ..h
            }
            .sealed(),
            "size overflow",
        ),
    ];
    for (header, expected) in cases {
        let msg = decode(&header, &p).unwrap_err().to_string();
        assert!(
            msg.contains(expected),
            "{msg:?} should mention {expected:?}"
        );
    }
}

#[test]
fn content_errors_name_the_column() {
    let b = sample();
    let (h, p) = encode(&b);
    let at = |kind: SectionKind| h.section(kind).offset as usize;

    let mut q = p.clone();
    q[at(SectionKind::Stopped) + 2] = 7;
    assert_eq!(
        decode(&reseal(h, &q), &q).unwrap_err(),
        WireError::BadFlag {
            column: "stopped",
            row: 2,
            value: 7
        }
    );

    let mut q = p.clone();
    let r = at(SectionKind::Rewards) + 4 * 3;
    q[r..r + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    assert_eq!(
        decode(&reseal(h, &q), &q).unwrap_err(),
        WireError::Batch(BatchError::NonFinite {
            column: "rewards",
            row: 3
        })
    );

    // a safe episode (0) that claims a stop flag
    let mut q = p.clone();
    q[at(SectionKind::Stopped)] = 1;
    assert!(matches!(
        decode(&reseal(h, &q), &q).unwrap_err(),
        WireError::Batch(BatchError::Episode { .. })
    ));

    // step column out of order
    let mut q = p.clone();
    let s = at(SectionKind::Step) + 4;
    q[s..s + 4].copy_from_slice(&5u32.to_le_bytes());
    assert!(matches!(
        decode(&reseal(h, &q), &q).unwrap_err(),
        WireError::Batch(BatchError::Episode { .. })
    ));

    // policy name that is not UTF-8
    let mut q = p.clone();
    q[at(SectionKind::PolicyNames)] = 0xFF;
    let msg = decode(&reseal(h, &q), &q).unwrap_err().to_string();
    assert!(
        msg.contains("episode record 0") && msg.contains("UTF-8"),
        "{msg}"
    );

    // unknown meta flags
    let mut q = p.clone();
    q[at(SectionKind::Episodes) + 20] = 0x80;
    let msg = decode(&reseal(h, &q), &q).unwrap_err().to_string();
    assert!(msg.contains("unknown flags"), "{msg}");

    // episode_starts not reaching the end
    let mut q = p.clone();
    let e = at(SectionKind::EpisodeStarts) + 8 * b.num_episodes();
    q[e..e + 8].copy_from_slice(&1u64.to_le_bytes());
    assert!(matches!(
        decode(&reseal(h, &q), &q).unwrap_err(),
        WireError::Batch(BatchError::EpisodeStarts(_))
    ));

    // nonzero padding is covered by the checksum
    let mut q = p.clone();
    q[at(SectionKind::Observations) + h.section(SectionKind::Observations).len as usize] = 1;
    assert!(matches!(
        decode(&h, &q).unwrap_err(),
        WireError::PayloadChecksum { .. }
    ));
}

#[test]
fn encode_refuses_inconsistent_batches_and_wrong_buffers() {
    let mut b = sample();
    b.actions.pop();
    assert_eq!(
        encoded_len(&b).unwrap_err(),
        WireError::Batch(BatchError::ColumnLength {
            column: "actions",
            got: 39,
            expected: 40
        })
    );
    let b = sample();
    let len = encoded_len(&b).unwrap();
    let mut small = vec![0; len - 1];
    assert_eq!(
        encode_into(&b, IDS, &mut small).unwrap_err(),
        WireError::BufferSize {
            got: len - 1,
            expected: len
        }
    );
}

#[test]
fn reassembler_checks_order_and_sizes() {
    let (h, p) = encode(&sample());
    let max = 100;
    let chunks: Vec<&[u8]> = split(&p, max).unwrap().collect();
    assert!(chunks.len() > 3);

    let mut r = Reassembler::new(h, max, 1 << 20).unwrap();
    r.push(0, chunks[0]).unwrap();
    assert_eq!(
        r.push(2, chunks[2]).unwrap_err(),
        WireError::ChunkOrder {
            got: 2,
            expected: 1
        }
    );
    let msg = r.push(1, &chunks[1][..50]).unwrap_err().to_string();
    assert!(msg.contains("only the last chunk may be shorter"), "{msg}");
    let msg = r.push(1, &[0; 101]).unwrap_err().to_string();
    assert!(msg.contains("expected 1..=100"), "{msg}");
    r.push(1, chunks[1]).unwrap();
    assert_eq!(
        r.finish().unwrap_err(),
        WireError::Incomplete {
            received: 200,
            expected: p.len() as u64
        }
    );

    // more bytes than the header announced
    let mut r = Reassembler::new(h, p.len(), 1 << 20).unwrap();
    let mut long = p.clone();
    long.push(0);
    assert!(r.push(0, &long).is_err());

    // oversized payloads are refused before allocating
    assert_eq!(
        Reassembler::new(h, max, 16).unwrap_err(),
        WireError::PayloadTooLarge {
            len: p.len() as u64,
            max: 16
        }
    );
    assert!(Reassembler::new(BatchHeader { job_id: 0, ..h }, max, 1 << 20).is_err());
    assert!(split(&p, 0).is_err());
}

#[test]
fn uninit_encoding_matches() {
    let b = sample();
    let (h, p) = encode(&b);
    let mut buf = vec![std::mem::MaybeUninit::<u8>::uninit(); p.len()];
    let h2 = encode_into_uninit(&b, IDS, &mut buf).unwrap();
    assert_eq!(h, h2);
}
