#![allow(clippy::single_range_in_vec_init)] // shard lists of one range are the point here

use super::*;
use proptest::prelude::*;

fn job(id: &str, episodes: u64) -> NewJob {
    NewJob {
        job_id: id.into(),
        kind: "generate".into(),
        spec_json: "{}".into(),
        env: "reach".into(),
        method: "sparse".into(),
        seed: 7,
        episodes,
    }
}

#[test]
fn split_covers_every_id_once() {
    assert_eq!(split_episodes(10, 4), vec![0..4, 4..8, 8..10]);
    assert_eq!(split_episodes(8, 4), vec![0..4, 4..8]);
    assert_eq!(split_episodes(3, 0), vec![0..1, 1..2, 2..3]);
    assert!(split_episodes(0, 4).is_empty());
}

#[test]
fn lifecycle_lease_complete_succeed() {
    let s = Store::open_in_memory().unwrap();
    assert_eq!(s.schema_version().unwrap(), schema::VERSION);
    let j = s
        .create_job(&job("a", 10), &split_episodes(10, 4), 100)
        .unwrap();
    assert_eq!(
        (j.state, j.shards_total, j.shards_done),
        (JobState::Queued, 3, 0)
    );
    assert!(matches!(
        s.create_job(&job("a", 10), &[0..10], 100),
        Err(StoreError::Exists(_))
    ));
    let l0 = s.lease_shard("x", 200, 1000).unwrap().unwrap();
    assert_eq!((l0.shard_id, l0.attempt, l0.episodes.clone()), (0, 1, 0..4));
    assert_eq!(s.get_job("a").unwrap().unwrap().state, JobState::Running);
    let l1 = s.lease_shard("y", 200, 1000).unwrap().unwrap();
    let l2 = s.lease_shard("y", 200, 1000).unwrap().unwrap();
    assert_eq!((l1.shard_id, l2.shard_id), (1, 2));
    assert!(s.lease_shard("z", 300, 1000).unwrap().is_none());
    for l in [&l0, &l1, &l2] {
        let n = l.episodes.end - l.episodes.start;
        assert_eq!(
            s.complete_shard("a", l.shard_id, "x", n, n * 10, 400)
                .unwrap(),
            Completion::Recorded
        );
    }
    assert_eq!(
        s.complete_shard("a", 1, "y", 4, 40, 500).unwrap(),
        Completion::AlreadyDone
    );
    let j = s.get_job("a").unwrap().unwrap();
    assert_eq!((j.shards_done, j.episodes_done, j.steps_done), (3, 10, 100));
    s.set_result("a", r#"{"ok":1}"#, 550).unwrap();
    assert!(s.succeed_job("a", "/tmp/x.parquet", 600).unwrap());
    let j = s.get_job("a").unwrap().unwrap();
    assert_eq!(j.state, JobState::Succeeded);
    assert_eq!(j.output_path.as_deref(), Some("/tmp/x.parquet"));
    assert_eq!(j.result_json.as_deref(), Some(r#"{"ok":1}"#));
    // terminal jobs neither cancel nor fail
    assert_eq!(s.cancel_job("a", 700).unwrap().state, JobState::Succeeded);
    assert!(!s.fail_job("a", "late", 700).unwrap());
}

#[test]
fn expired_lease_is_reissued_and_late_completion_counts_once() {
    let s = Store::open_in_memory().unwrap();
    s.create_job(&job("a", 4), &[0..4], 0).unwrap();
    let first = s.lease_shard("dead", 0, 100).unwrap().unwrap();
    assert!(
        s.lease_shard("b", 50, 100).unwrap().is_none(),
        "lease still live"
    );
    // heartbeat of another actor does not extend it; its own does
    assert_eq!(s.heartbeat("b", Some(("a", 0, 1)), 60, 100).unwrap(), 0);
    assert_eq!(s.heartbeat("dead", Some(("a", 0, 1)), 60, 100).unwrap(), 1);
    assert!(s.lease_shard("b", 150, 100).unwrap().is_none());
    let second = s.lease_shard("b", 160, 100).unwrap().unwrap();
    assert_eq!((second.shard_id, second.attempt), (first.shard_id, 2));
    // the stale lease can no longer release the shard
    assert_eq!(
        s.release_shard("a", 0, first.attempt, "late", 165).unwrap(),
        Release::Stale
    );
    assert_eq!(
        s.complete_shard("a", 0, "b", 4, 9, 170).unwrap(),
        Completion::Recorded
    );
    assert_eq!(
        s.complete_shard("a", 0, "dead", 4, 9, 180).unwrap(),
        Completion::AlreadyDone
    );
    let j = s.get_job("a").unwrap().unwrap();
    assert_eq!((j.episodes_done, j.steps_done), (4, 9));
}

#[test]
fn release_cancel_and_reissue() {
    let s = Store::open_in_memory().unwrap();
    s.create_job(&job("a", 4), &[0..2, 2..4], 0).unwrap();
    let l = s.lease_shard("x", 0, 1000).unwrap().unwrap();
    assert_eq!(
        s.release_shard("a", l.shard_id, l.attempt, "boom", 0)
            .unwrap(),
        Release::Retry
    );
    // a retry waits behind the shards not yet tried
    let fresh = s.lease_shard("x", 1, 1000).unwrap().unwrap();
    assert_eq!((fresh.shard_id, fresh.attempt), (1, 1));
    let again = s.lease_shard("x", 1, 1000).unwrap().unwrap();
    assert_eq!((again.shard_id, again.attempt), (0, 2));
    s.complete_shard("a", 0, "x", 2, 2, 2).unwrap();
    assert_eq!(
        s.release_shard("a", 1, 1, "boom", 2).unwrap(),
        Release::Retry
    );
    s.reissue_shards("a", &[0], 3).unwrap();
    assert_eq!(s.shards("a").unwrap(), vec![(0..2, false), (2..4, false)]);
    assert_eq!(s.cancel_job("a", 4).unwrap().state, JobState::Cancelled);
    assert!(s.lease_shard("x", 5, 1000).unwrap().is_none());
    assert_eq!(
        s.complete_shard("a", 1, "x", 2, 2, 6).unwrap(),
        Completion::JobClosed
    );
    assert!(matches!(
        s.complete_shard("a", 9, "x", 2, 2, 6),
        Err(StoreError::NotFound(_))
    ));
}

/// A store written by schema 1 opens under the current schema with its data.
#[test]
fn migrates_an_old_store() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("jobs.sqlite");
    {
        let mut conn = Connection::open(&path).unwrap();
        let tx = conn.transaction().unwrap();
        tx.execute_batch(schema::MIGRATIONS[0]).unwrap();
        tx.pragma_update(None, "user_version", 1).unwrap();
        tx.execute(
            "INSERT INTO jobs (job_id, kind, spec_json, state, stage, env, method, seed, episodes, created_ms, updated_ms) \
             VALUES ('old', 'generate', '{}', 'queued', 'rollout', 'reach', 'sparse', 1, 2, 0, 0)",
            [],
        )
        .unwrap();
        tx.commit().unwrap();
    }
    let s = Store::open(&path).unwrap();
    assert_eq!(s.schema_version().unwrap(), schema::VERSION);
    let j = s.get_job("old").unwrap().unwrap();
    assert_eq!((j.state, j.result_json), (JobState::Queued, None));
}

#[test]
fn survives_reopen() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("jobs.sqlite");
    {
        let s = Store::open(&path).unwrap();
        s.create_job(&job("a", 4), &[0..2, 2..4], 0).unwrap();
        s.lease_shard("x", 0, 100).unwrap().unwrap();
        s.complete_shard("a", 0, "x", 2, 5, 1).unwrap();
    }
    let s = Store::open(&path).unwrap();
    assert_eq!(s.schema_version().unwrap(), schema::VERSION);
    let running = s.jobs_in_state(JobState::Running).unwrap();
    assert_eq!(running.len(), 1);
    assert_eq!((running[0].shards_done, running[0].steps_done), (1, 5));
    let l = s.lease_shard("y", 10, 100).unwrap().unwrap();
    assert_eq!(l.shard_id, 1);
    assert_eq!(s.list_jobs(10).unwrap().len(), 1);
}

#[derive(Debug, Clone)]
enum Op {
    Lease(u8),
    Heartbeat(u8),
    Complete(u8),
    Release(u8),
    Tick(u8),
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        (0u8..3).prop_map(Op::Lease),
        (0u8..3).prop_map(Op::Heartbeat),
        (0u8..3).prop_map(Op::Complete),
        (0u8..3).prop_map(Op::Release),
        (1u8..200).prop_map(Op::Tick),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    /// Whatever actors lease, forget, release, complete twice or late: every shard is
    /// recorded done at most once, and finishing the queue with one healthy actor completes
    /// every episode exactly once.
    #[test]
    fn every_episode_exactly_once(ops in proptest::collection::vec(op(), 0..60)) {
        // exactly-once is independent of the attempt budget (tested on its own below)
        let s = Store::open_in_memory().unwrap().with_max_attempts(u32::MAX);
        let shards = split_episodes(23, 4);
        s.create_job(&job("a", 23), &shards, 0).unwrap();
        let mut now = 0i64;
        let mut held: Vec<Vec<Lease>> = vec![Vec::new(); 3];
        let mut recorded = vec![0u32; shards.len()];
        for o in ops {
            match o {
                Op::Lease(a) => {
                    if let Some(l) = s.lease_shard(&a.to_string(), now, 100).unwrap() {
                        held[a as usize].push(l);
                    }
                }
                Op::Heartbeat(a) => {
                    let last = held[a as usize].last().map(|l| ("a", l.shard_id, l.attempt));
                    s.heartbeat(&a.to_string(), last, now, 100).unwrap();
                }
                Op::Complete(a) => {
                    if let Some(l) = held[a as usize].pop() {
                        let n = l.episodes.end - l.episodes.start;
                        if s.complete_shard("a", l.shard_id, &a.to_string(), n, n, now).unwrap()
                            == Completion::Recorded
                        {
                            recorded[l.shard_id as usize] += 1;
                        }
                    }
                }
                Op::Release(a) => {
                    if let Some(l) = held[a as usize].pop() {
                        s.release_shard("a", l.shard_id, l.attempt, "op", now).unwrap();
                    }
                }
                Op::Tick(d) => now += i64::from(d),
            }
        }
        now += 1000;
        while let Some(l) = s.lease_shard("healthy", now, 100).unwrap() {
            let n = l.episodes.end - l.episodes.start;
            if s.complete_shard("a", l.shard_id, "healthy", n, n, now).unwrap() == Completion::Recorded {
                recorded[l.shard_id as usize] += 1;
            }
        }
        prop_assert!(recorded.iter().all(|&r| r == 1), "{:?}", recorded);
        let j = s.get_job("a").unwrap().unwrap();
        prop_assert_eq!((j.shards_done, j.episodes_done), (shards.len() as u32, 23));
    }
}

#[test]
fn a_poison_shard_fails_its_job_and_starves_no_other() {
    let s = Store::open_in_memory().unwrap().with_max_attempts(3);
    s.create_job(&job("poison", 2), &[0..2], 0).unwrap();
    s.create_job(&job("fine", 2), &[0..2], 10).unwrap();
    // The poison job is older, so its shard goes first; after one failure the newer job's
    // fresh shard comes before the poison shard's retry.
    let l = s.lease_shard("x", 20, 1000).unwrap().unwrap();
    assert_eq!((l.job_id.as_str(), l.attempt), ("poison", 1));
    assert_eq!(
        s.release_shard("poison", 0, 1, "panicked", 21).unwrap(),
        Release::Retry
    );
    let other = s.lease_shard("y", 22, 1000).unwrap().unwrap();
    assert_eq!(other.job_id, "fine");
    for attempt in 2..=3 {
        let l = s.lease_shard("x", 30, 1000).unwrap().unwrap();
        assert_eq!((l.job_id.as_str(), l.attempt), ("poison", attempt));
        let r = s
            .release_shard("poison", 0, attempt, "cannot sample empty range", 31)
            .unwrap();
        assert_eq!(
            r,
            if attempt < 3 {
                Release::Retry
            } else {
                Release::JobFailed
            }
        );
    }
    let j = s.get_job("poison").unwrap().unwrap();
    assert_eq!(j.state, JobState::Failed);
    let e = j.error.unwrap();
    assert!(
        e.contains("3 attempts") && e.contains("cannot sample empty range"),
        "{e}"
    );
    assert!(
        s.lease_shard("x", 40, 1000).unwrap().is_none(),
        "nothing left to lease"
    );
    assert_eq!(s.get_job("fine").unwrap().unwrap().state, JobState::Running);
}

#[test]
fn a_lease_that_expires_on_its_last_attempt_fails_the_job() {
    let s = Store::open_in_memory().unwrap().with_max_attempts(2);
    s.create_job(&job("a", 2), &[0..2], 0).unwrap();
    assert_eq!(s.lease_shard("dies", 0, 100).unwrap().unwrap().attempt, 1);
    assert_eq!(s.lease_shard("dies", 100, 100).unwrap().unwrap().attempt, 2);
    assert!(s.lease_shard("b", 200, 100).unwrap().is_none());
    let j = s.get_job("a").unwrap().unwrap();
    assert_eq!(j.state, JobState::Failed);
    assert!(j.error.unwrap().contains("expired"));
}

#[test]
fn gauges_count_jobs_and_lease_states() {
    let s = Store::open_in_memory().unwrap();
    s.create_job(&job("a", 6), &[0..2, 2..4, 4..6], 0).unwrap();
    s.create_job(&job("b", 2), &[0..2], 1).unwrap();
    let g = s.gauges(0).unwrap();
    let jobs = |g: &StoreGauges, st: JobState| g.jobs.iter().find(|(s, _)| *s == st).unwrap().1;
    assert_eq!(jobs(&g, JobState::Queued), 2);
    assert_eq!(jobs(&g, JobState::Failed), 0);
    assert_eq!(
        (g.shards_pending, g.shards_leased, g.shards_expired),
        (4, 0, 0)
    );
    let first = s.lease_shard("x", 10, 100).unwrap().unwrap();
    assert!(!first.after_expiry);
    s.lease_shard("x", 10, 100).unwrap().unwrap();
    let g = s.gauges(50).unwrap();
    assert_eq!(
        (g.shards_pending, g.shards_leased, g.shards_expired),
        (2, 2, 0)
    );
    assert_eq!(jobs(&g, JobState::Running), 1);
    // both leases run out; the next lease takes an expired shard before a fresh one
    let g = s.gauges(200).unwrap();
    assert_eq!(
        (g.shards_pending, g.shards_leased, g.shards_expired),
        (2, 0, 2)
    );
    let again = s.lease_shard("y", 200, 100).unwrap().unwrap();
    assert_eq!(again.attempt, 1, "fewest attempts first: a fresh shard");
    assert!(!again.after_expiry);
    s.cancel_job("b", 210).unwrap();
    let l = s.lease_shard("y", 220, 100).unwrap().unwrap();
    assert!(l.after_expiry && l.attempt == 2, "{l:?}");
    let g = s.gauges(220).unwrap();
    assert_eq!(jobs(&g, JobState::Cancelled), 1);
}

#[test]
fn a_heartbeat_extends_only_the_lease_being_worked_on() {
    let s = Store::open_in_memory().unwrap();
    s.create_job(&job("a", 4), &[0..2, 2..4], 0).unwrap();
    // the actor leased shard 0, could not hand it back (the coordinator was down), and
    // went on to shard 1: its heartbeats name shard 1 only
    let abandoned = s.lease_shard("x", 0, 100).unwrap().unwrap();
    let current = s.lease_shard("x", 10, 100).unwrap().unwrap();
    for t in [50, 90, 130, 170] {
        assert_eq!(
            s.heartbeat("x", Some(("a", current.shard_id, current.attempt)), t, 100)
                .unwrap(),
            1
        );
    }
    let again = s.lease_shard("y", 180, 100).unwrap().unwrap();
    assert_eq!((again.shard_id, again.attempt), (abandoned.shard_id, 2));
    assert!(again.after_expiry);
    // an idle actor's heartbeat extends nothing
    assert_eq!(s.heartbeat("x", None, 190, 100).unwrap(), 0);
}
