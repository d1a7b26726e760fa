//! How a client stream ends: with a [`v1::StreamEnd`] that counts its data messages. tonic
//! turns a cancelled or timed-out request stream into a normal end of stream, so a server
//! that treated "no more messages" as "complete" would store half a shard or label half a
//! request; every streamed request therefore closes with this message, and without it the
//! server discards what it received.

use tonic::{Status, Streaming};

use crate::{FieldError, v1};

/// The closing message of a stream that carried `messages` data messages.
pub fn end(messages: usize) -> v1::StreamEnd {
    v1::StreamEnd {
        messages: messages as u64,
    }
}

/// The answer to a stream that ended without its [`v1::StreamEnd`].
pub fn cut() -> Status {
    Status::from(FieldError::new(
        "end",
        "the stream ended without its StreamEnd message (cancelled, timed out or cut off); \
         nothing it carried was kept",
    ))
}

/// Check a [`v1::StreamEnd`] against the `received` data messages, and that nothing follows.
pub async fn finish<T>(
    end: &v1::StreamEnd,
    received: u64,
    stream: &mut Streaming<T>,
) -> Result<(), Status> {
    if end.messages != received {
        return Err(Status::from(FieldError::new(
            "end.messages",
            format!(
                "{} but {received} data messages arrived; nothing was kept",
                end.messages
            ),
        )));
    }
    if stream.message().await?.is_some() {
        return Err(Status::from(FieldError::new(
            "end",
            "messages followed the StreamEnd",
        )));
    }
    Ok(())
}

/// A whole PutShard stream: the key, the chunks, the end.
pub fn put_shard_messages(
    key: v1::ShardKey,
    chunks: Vec<v1::TrajectoryChunk>,
) -> Vec<v1::PutShardRequest> {
    use v1::put_shard_request::Msg;
    let n = chunks.len();
    std::iter::once(Msg::Key(key))
        .chain(chunks.into_iter().map(Msg::Chunk))
        .chain(std::iter::once(Msg::End(end(n))))
        .map(|m| v1::PutShardRequest { msg: Some(m) })
        .collect()
}

/// A whole Redistribute or Fit stream: the header, the chunks (none when the header names a
/// job's stored shards), the end.
pub fn redistribute_messages(
    header: v1::RedistributeHeader,
    chunks: Vec<v1::TrajectoryChunk>,
) -> Vec<v1::RedistributeRequest> {
    use v1::redistribute_request::Msg;
    let n = chunks.len();
    std::iter::once(Msg::Header(header))
        .chain(chunks.into_iter().map(Msg::Chunk))
        .chain(std::iter::once(Msg::End(end(n))))
        .map(|m| v1::RedistributeRequest { msg: Some(m) })
        .collect()
}

/// A whole LabelTrajectories stream: the header, the trajectories, the end.
pub fn label_messages(
    header: v1::LabelHeader,
    trajectories: Vec<v1::UserTrajectory>,
) -> Vec<v1::LabelRequest> {
    use v1::label_request::Msg;
    let n = trajectories.len();
    std::iter::once(Msg::Header(header))
        .chain(trajectories.into_iter().map(Msg::Trajectory))
        .chain(std::iter::once(Msg::End(end(n))))
        .map(|m| v1::LabelRequest { msg: Some(m) })
        .collect()
}
