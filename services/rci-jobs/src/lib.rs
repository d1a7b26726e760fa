//! The durable ledger of labeling jobs: jobs, their shards (episode-id ranges an actor leases)
//! and progress, in SQLite. It knows nothing of gRPC, tokio or the algorithms; a job's spec
//! is an opaque JSON string the coordinator owns.
//!
//! Exactly-once shards: a shard moves `pending -> leased -> done` and never leaves `done`.
//! A lease carries a deadline; an expired lease is handed out again (its `attempt` grows), and
//! [`Store::complete_shard`] is idempotent, so an actor that dies or stalls loses no episode
//! and a late completion of a re-issued shard counts nothing twice. Every state change is
//! one transaction, and times are passed in (`now_ms`) so tests control the clock.

mod schema;

use std::fmt;
use std::ops::Range;
use std::path::Path;
use std::str::FromStr;
use std::sync::{Mutex, MutexGuard};

use rusqlite::{Connection, OptionalExtension, params};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("sqlite: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("job `{0}` not found")]
    NotFound(String),
    #[error("job `{0}` already exists")]
    Exists(String),
    #[error("corrupt store: {0}")]
    Corrupt(String),
    #[error("schema version {found} is newer than this build's {supported}")]
    TooNew { found: i64, supported: i64 },
}

pub type Result<T> = std::result::Result<T, StoreError>;

/// Where a job stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    pub const ALL: [JobState; 5] = [
        Self::Queued,
        Self::Running,
        Self::Succeeded,
        Self::Failed,
        Self::Cancelled,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Succeeded => "succeeded",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
        }
    }

    pub fn is_terminal(self) -> bool {
        matches!(self, Self::Succeeded | Self::Failed | Self::Cancelled)
    }
}

impl fmt::Display for JobState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for JobState {
    type Err = StoreError;
    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|j| j.name() == s)
            .ok_or_else(|| StoreError::Corrupt(format!("unknown job state `{s}`")))
    }
}

/// What a new job is: the store keeps the descriptive fields for listing and the spec as
/// the coordinator serialised it.
#[derive(Debug, Clone, PartialEq)]
pub struct NewJob {
    pub job_id: String,
    pub kind: String,
    pub spec_json: String,
    pub env: String,
    pub method: String,
    pub seed: u64,
    pub episodes: u64,
}

/// A job with its progress, as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    pub job_id: String,
    pub kind: String,
    pub spec_json: String,
    pub state: JobState,
    /// `rollout`, `redistribute`, `write`, `done` (free text to the store).
    pub stage: String,
    pub env: String,
    pub method: String,
    pub seed: u64,
    pub episodes: u64,
    pub output_path: Option<String>,
    pub error: Option<String>,
    pub created_ms: i64,
    pub updated_ms: i64,
    /// What the job produced besides its dataset (JSON; the coordinator's format).
    pub result_json: Option<String>,
    pub shards_total: u32,
    pub shards_done: u32,
    pub episodes_done: u64,
    pub steps_done: u64,
}

/// A shard handed to an actor until `deadline_ms`.
#[derive(Debug, Clone, PartialEq)]
pub struct Lease {
    pub job_id: String,
    pub shard_id: u32,
    pub attempt: u32,
    pub episodes: Range<u64>,
    pub deadline_ms: i64,
    /// The job's spec, so the actor needs no second call.
    pub spec_json: String,
    /// The shard was leased before and that lease expired (its actor died or hung).
    pub after_expiry: bool,
}

/// What the store holds now, for the metrics (see [`Store::gauges`]).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct StoreGauges {
    /// Jobs per state, every state listed (0 where none).
    pub jobs: Vec<(JobState, u64)>,
    /// Shards of open jobs waiting for an actor (never leased, or given back).
    pub shards_pending: u64,
    /// Shards of open jobs under a live lease.
    pub shards_leased: u64,
    /// Shards of open jobs whose lease expired and that no actor has taken again yet.
    pub shards_expired: u64,
}

/// The outcome of [`Store::complete_shard`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Completion {
    /// The shard is now done (this call did it).
    Recorded,
    /// It was done already: nothing changed.
    AlreadyDone,
    /// The job is cancelled or finished: nothing changed.
    JobClosed,
}

/// The job store. Cheap to share behind an `Arc`; calls serialize on one connection (they
/// are short transactions on a local file in WAL mode).
#[derive(Debug)]
pub struct Store {
    conn: Mutex<Connection>,
    max_attempts: u32,
}

/// Lease attempts a shard gets before its job fails ([`Store::with_max_attempts`]).
pub const DEFAULT_MAX_ATTEMPTS: u32 = 5;

/// What [`Store::release_shard`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Release {
    /// The shard is pending again and will be leased anew.
    Retry,
    /// The shard used its last attempt: the job is failed with the actor's error.
    JobFailed,
    /// Not the shard's current lease (an old attempt, or no longer leased): nothing changed.
    Stale,
}

const JOB_COLUMNS: &str = "j.job_id, j.kind, j.spec_json, j.state, j.stage, j.env, j.method, \
     j.seed, j.episodes, j.output_path, j.error, j.created_ms, j.updated_ms, j.result_json, \
     (SELECT COUNT(*) FROM shards s WHERE s.job_id = j.job_id), \
     (SELECT COUNT(*) FROM shards s WHERE s.job_id = j.job_id AND s.state = 'done'), \
     (SELECT COALESCE(SUM(s.episodes), 0) FROM shards s WHERE s.job_id = j.job_id AND s.state = 'done'), \
     (SELECT COALESCE(SUM(s.steps), 0) FROM shards s WHERE s.job_id = j.job_id AND s.state = 'done')";

fn job_from_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<(JobRecord, String)> {
    let state: String = r.get(3)?;
    Ok((
        JobRecord {
            job_id: r.get(0)?,
            kind: r.get(1)?,
            spec_json: r.get(2)?,
            state: JobState::Queued,
            stage: r.get(4)?,
            env: r.get(5)?,
            method: r.get(6)?,
            seed: r.get::<_, i64>(7)? as u64,
            episodes: r.get::<_, i64>(8)? as u64,
            output_path: r.get(9)?,
            error: r.get(10)?,
            created_ms: r.get(11)?,
            updated_ms: r.get(12)?,
            result_json: r.get(13)?,
            shards_total: r.get::<_, i64>(14)? as u32,
            shards_done: r.get::<_, i64>(15)? as u32,
            episodes_done: r.get::<_, i64>(16)? as u64,
            steps_done: r.get::<_, i64>(17)? as u64,
        },
        state,
    ))
}

fn finish_row((mut job, state): (JobRecord, String)) -> Result<JobRecord> {
    job.state = state.parse()?;
    Ok(job)
}

impl Store {
    /// Open (or create) the store at `path` and bring its schema up to date.
    pub fn open(path: &Path) -> Result<Self> {
        let conn = Connection::open(path)?;
        conn.pragma_update(None, "journal_mode", "WAL")?;
        conn.pragma_update(None, "synchronous", "NORMAL")?;
        Self::init(conn)
    }

    /// A throwaway store (tests).
    pub fn open_in_memory() -> Result<Self> {
        Self::init(Connection::open_in_memory()?)
    }

    fn init(mut conn: Connection) -> Result<Self> {
        conn.pragma_update(None, "foreign_keys", "ON")?;
        conn.busy_timeout(std::time::Duration::from_secs(5))?;
        schema::migrate(&mut conn)?;
        Ok(Self {
            conn: Mutex::new(conn),
            max_attempts: DEFAULT_MAX_ATTEMPTS,
        })
    }

    /// Fail a job once one of its shards has been leased `n` times without completing (each
    /// release by a failing actor, or each lease that expired, is one attempt), so a poison
    /// job ends instead of cycling forever.
    pub fn with_max_attempts(mut self, n: u32) -> Self {
        self.max_attempts = n.max(1);
        self
    }

    fn conn(&self) -> MutexGuard<'_, Connection> {
        // A panic while holding the lock cannot leave a transaction half-applied (SQLite
        // rolls it back), so a poisoned lock is still safe to use.
        self.conn.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Schema version (number of migrations applied).
    pub fn schema_version(&self) -> Result<i64> {
        Ok(self
            .conn()
            .query_row("PRAGMA user_version", [], |r| r.get(0))?)
    }

    /// Store a queued job and its shards in one transaction.
    pub fn create_job(
        &self,
        job: &NewJob,
        shards: &[Range<u64>],
        now_ms: i64,
    ) -> Result<JobRecord> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let exists: bool = tx.query_row(
            "SELECT EXISTS(SELECT 1 FROM jobs WHERE job_id = ?1)",
            [&job.job_id],
            |r| r.get(0),
        )?;
        if exists {
            return Err(StoreError::Exists(job.job_id.clone()));
        }
        tx.execute(
            "INSERT INTO jobs (job_id, kind, spec_json, state, stage, env, method, seed, episodes, created_ms, updated_ms) \
             VALUES (?1, ?2, ?3, 'queued', 'rollout', ?4, ?5, ?6, ?7, ?8, ?8)",
            params![
                job.job_id,
                job.kind,
                job.spec_json,
                job.env,
                job.method,
                job.seed as i64,
                job.episodes as i64,
                now_ms
            ],
        )?;
        {
            let mut ins = tx.prepare(
                "INSERT INTO shards (job_id, shard_id, episode_start, episode_end, state, attempt) \
                 VALUES (?1, ?2, ?3, ?4, 'pending', 0)",
            )?;
            for (i, r) in shards.iter().enumerate() {
                ins.execute(params![job.job_id, i as i64, r.start as i64, r.end as i64])?;
            }
        }
        tx.commit()?;
        drop(conn);
        self.get_job(&job.job_id)?
            .ok_or_else(|| StoreError::NotFound(job.job_id.clone()))
    }

    pub fn get_job(&self, job_id: &str) -> Result<Option<JobRecord>> {
        let conn = self.conn();
        let row = conn
            .query_row(
                &format!("SELECT {JOB_COLUMNS} FROM jobs j WHERE j.job_id = ?1"),
                [job_id],
                job_from_row,
            )
            .optional()?;
        row.map(finish_row).transpose()
    }

    /// The most recent jobs first.
    pub fn list_jobs(&self, limit: u32) -> Result<Vec<JobRecord>> {
        let conn = self.conn();
        let mut st = conn.prepare(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs j ORDER BY j.created_ms DESC, j.job_id DESC LIMIT ?1"
        ))?;
        let rows = st.query_map([i64::from(limit)], job_from_row)?;
        rows.map(|r| finish_row(r?)).collect()
    }

    /// Jobs in a state (oldest first): the coordinator resumes `running` ones on start.
    pub fn jobs_in_state(&self, state: JobState) -> Result<Vec<JobRecord>> {
        let conn = self.conn();
        let mut st = conn.prepare(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs j WHERE j.state = ?1 ORDER BY j.created_ms, j.job_id"
        ))?;
        let rows = st.query_map([state.name()], job_from_row)?;
        rows.map(|r| finish_row(r?)).collect()
    }

    /// Cancel a job that is not finished; a finished one is returned unchanged.
    pub fn cancel_job(&self, job_id: &str, now_ms: i64) -> Result<JobRecord> {
        self.conn().execute(
            "UPDATE jobs SET state = 'cancelled', updated_ms = ?2 \
             WHERE job_id = ?1 AND state IN ('queued', 'running')",
            params![job_id, now_ms],
        )?;
        self.get_job(job_id)?
            .ok_or_else(|| StoreError::NotFound(job_id.to_string()))
    }

    /// Record the job's current stage (it stays running).
    pub fn set_stage(&self, job_id: &str, stage: &str, now_ms: i64) -> Result<()> {
        self.conn().execute(
            "UPDATE jobs SET stage = ?2, updated_ms = ?3 WHERE job_id = ?1",
            params![job_id, stage, now_ms],
        )?;
        Ok(())
    }

    /// Attach a result (JSON) to a job.
    pub fn set_result(&self, job_id: &str, result_json: &str, now_ms: i64) -> Result<()> {
        self.conn().execute(
            "UPDATE jobs SET result_json = ?2, updated_ms = ?3 WHERE job_id = ?1",
            params![job_id, result_json, now_ms],
        )?;
        Ok(())
    }

    /// Mark a running (or queued) job succeeded with its output; `false` if it was no longer
    /// open (cancelled meanwhile).
    pub fn succeed_job(&self, job_id: &str, output_path: &str, now_ms: i64) -> Result<bool> {
        let n = self.conn().execute(
            "UPDATE jobs SET state = 'succeeded', stage = 'done', output_path = ?2, updated_ms = ?3 \
             WHERE job_id = ?1 AND state IN ('queued', 'running')",
            params![job_id, output_path, now_ms],
        )?;
        Ok(n == 1)
    }

    /// Mark an open job failed; `false` if it was no longer open.
    pub fn fail_job(&self, job_id: &str, error: &str, now_ms: i64) -> Result<bool> {
        Ok(fail_open(&self.conn(), job_id, error, now_ms)?)
    }

    /// Record an actor (re)joining.
    pub fn register_actor(&self, actor_id: &str, name: &str, now_ms: i64) -> Result<()> {
        self.conn().execute(
            "INSERT INTO actors (actor_id, name, registered_ms, last_seen_ms) VALUES (?1, ?2, ?3, ?3) \
             ON CONFLICT(actor_id) DO UPDATE SET name = excluded.name, last_seen_ms = excluded.last_seen_ms",
            params![actor_id, name, now_ms],
        )?;
        Ok(())
    }

    /// Lease the next shard to `actor_id` until `now_ms + ttl_ms`: among pending shards and
    /// shards whose lease expired, the one with the fewest attempts, then of the oldest open
    /// job, then the lowest id. Starts a queued job; fails a job whose shard's lease expired on
    /// its last attempt.
    pub fn lease_shard(&self, actor_id: &str, now_ms: i64, ttl_ms: i64) -> Result<Option<Lease>> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        // A shard whose lease expired on its last attempt fails its job (the actors holding it
        // died or hung every time).
        let exhausted: Vec<(String, i64, i64)> = tx
            .prepare(
                "SELECT s.job_id, s.shard_id, s.attempt FROM shards s JOIN jobs j ON j.job_id = s.job_id \
                 WHERE j.state IN ('queued', 'running') AND s.state = 'leased' \
                   AND s.lease_deadline_ms <= ?1 AND s.attempt >= ?2",
            )?
            .query_map(params![now_ms, i64::from(self.max_attempts)], |r| {
                Ok((r.get(0)?, r.get(1)?, r.get(2)?))
            })?
            .collect::<std::result::Result<_, _>>()?;
        for (job_id, shard_id, attempt) in exhausted {
            let why = format!(
                "shard {shard_id}: its lease expired on all {attempt} attempts (the actors \
                 holding it died or stopped heartbeating)"
            );
            fail_open(&tx, &job_id, &why, now_ms)?;
        }
        // Fewest attempts first, then the oldest job: a shard that keeps failing goes to the
        // back of the queue, so it cannot starve the jobs behind it.
        let found = tx
            .query_row(
                "SELECT s.job_id, s.shard_id, s.attempt, s.episode_start, s.episode_end, j.spec_json, \
                        s.state = 'leased' \
                 FROM shards s JOIN jobs j ON j.job_id = s.job_id \
                 WHERE j.state IN ('queued', 'running') \
                   AND (s.state = 'pending' OR (s.state = 'leased' AND s.lease_deadline_ms <= ?1)) \
                 ORDER BY s.attempt, j.created_ms, j.job_id, s.shard_id LIMIT 1",
                [now_ms],
                |r| {
                    Ok((
                        r.get::<_, String>(0)?,
                        r.get::<_, i64>(1)?,
                        r.get::<_, i64>(2)?,
                        r.get::<_, i64>(3)?,
                        r.get::<_, i64>(4)?,
                        r.get::<_, String>(5)?,
                        r.get::<_, bool>(6)?,
                    ))
                },
            )
            .optional()?;
        let Some((job_id, shard_id, attempt, start, end, spec_json, after_expiry)) = found else {
            tx.commit()?; // keep the failures recorded above
            return Ok(None);
        };
        let deadline = now_ms + ttl_ms;
        tx.execute(
            "UPDATE shards SET state = 'leased', attempt = ?3, actor_id = ?4, lease_deadline_ms = ?5 \
             WHERE job_id = ?1 AND shard_id = ?2",
            params![job_id, shard_id, attempt + 1, actor_id, deadline],
        )?;
        tx.execute(
            "UPDATE jobs SET state = 'running', updated_ms = ?2 WHERE job_id = ?1 AND state = 'queued'",
            params![job_id, now_ms],
        )?;
        tx.execute(
            "UPDATE actors SET last_seen_ms = ?2 WHERE actor_id = ?1",
            params![actor_id, now_ms],
        )?;
        tx.commit()?;
        Ok(Some(Lease {
            job_id,
            shard_id: shard_id as u32,
            attempt: attempt as u32 + 1,
            episodes: start as u64..end as u64,
            deadline_ms: deadline,
            spec_json,
            after_expiry,
        }))
    }

    /// Record that `actor_id` is alive and extend the lease it works on, `working_on`
    /// (job, shard, attempt), to `now_ms + ttl_ms`; returns how many leases were extended
    /// (0 or 1). Only the named lease: a lease the actor abandoned without handing it back
    /// (the coordinator was down) must expire, or it would be held as long as the actor
    /// lives.
    pub fn heartbeat(
        &self,
        actor_id: &str,
        working_on: Option<(&str, u32, u32)>,
        now_ms: i64,
        ttl_ms: i64,
    ) -> Result<u32> {
        let conn = self.conn();
        conn.execute(
            "UPDATE actors SET last_seen_ms = ?2 WHERE actor_id = ?1",
            params![actor_id, now_ms],
        )?;
        let Some((job_id, shard_id, attempt)) = working_on else {
            return Ok(0);
        };
        let n = conn.execute(
            "UPDATE shards SET lease_deadline_ms = ?2 \
             WHERE actor_id = ?1 AND state = 'leased' AND lease_deadline_ms > ?3 \
               AND job_id = ?4 AND shard_id = ?5 AND attempt = ?6 \
               AND job_id IN (SELECT job_id FROM jobs WHERE state IN ('queued', 'running'))",
            params![actor_id, now_ms + ttl_ms, now_ms, job_id, shard_id, attempt],
        )?;
        Ok(n as u32)
    }

    /// Record a shard done with its counts. Idempotent: the first completion of a shard wins,
    /// whichever lease attempt it comes from (a shard's content is a pure function of the
    /// job spec and its id range, so every attempt produced the same episodes); later ones
    /// change nothing.
    pub fn complete_shard(
        &self,
        job_id: &str,
        shard_id: u32,
        actor_id: &str,
        episodes: u64,
        steps: u64,
        now_ms: i64,
    ) -> Result<Completion> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let row = tx
            .query_row(
                "SELECT s.state, j.state FROM shards s JOIN jobs j ON j.job_id = s.job_id \
                 WHERE s.job_id = ?1 AND s.shard_id = ?2",
                params![job_id, i64::from(shard_id)],
                |r| Ok((r.get::<_, String>(0)?, r.get::<_, String>(1)?)),
            )
            .optional()?;
        let Some((shard_state, job_state)) = row else {
            return Err(StoreError::NotFound(format!("{job_id}/shard {shard_id}")));
        };
        if shard_state == "done" {
            return Ok(Completion::AlreadyDone);
        }
        if job_state.parse::<JobState>()?.is_terminal() {
            return Ok(Completion::JobClosed);
        }
        tx.execute(
            "UPDATE shards SET state = 'done', completed_by = ?3, episodes = ?4, steps = ?5, lease_deadline_ms = NULL \
             WHERE job_id = ?1 AND shard_id = ?2",
            params![job_id, i64::from(shard_id), actor_id, episodes as i64, steps as i64],
        )?;
        tx.execute(
            "UPDATE jobs SET updated_ms = ?2 WHERE job_id = ?1",
            params![job_id, now_ms],
        )?;
        tx.commit()?;
        Ok(Completion::Recorded)
    }

    /// Give a leased shard back at once (the actor failed it with `error`); only the current
    /// lease attempt can. On the shard's last attempt the job fails with that error.
    pub fn release_shard(
        &self,
        job_id: &str,
        shard_id: u32,
        attempt: u32,
        error: &str,
        now_ms: i64,
    ) -> Result<Release> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let n = tx.execute(
            "UPDATE shards SET state = 'pending', actor_id = NULL, lease_deadline_ms = NULL \
             WHERE job_id = ?1 AND shard_id = ?2 AND attempt = ?3 AND state = 'leased'",
            params![job_id, i64::from(shard_id), i64::from(attempt)],
        )?;
        let out = if n != 1 {
            Release::Stale
        } else if attempt >= self.max_attempts {
            let why =
                format!("shard {shard_id} failed on all {attempt} attempts; last error: {error}");
            fail_open(&tx, job_id, &why, now_ms)?;
            Release::JobFailed
        } else {
            Release::Retry
        };
        tx.commit()?;
        Ok(out)
    }

    /// Put done shards back to pending (their data was lost downstream) and the job back to
    /// the rollout stage.
    pub fn reissue_shards(&self, job_id: &str, shard_ids: &[u32], now_ms: i64) -> Result<()> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        for &s in shard_ids {
            tx.execute(
                "UPDATE shards SET state = 'pending', actor_id = NULL, lease_deadline_ms = NULL, \
                 episodes = NULL, steps = NULL, completed_by = NULL WHERE job_id = ?1 AND shard_id = ?2",
                params![job_id, i64::from(s)],
            )?;
        }
        tx.execute(
            "UPDATE jobs SET stage = 'rollout', updated_ms = ?2 WHERE job_id = ?1",
            params![job_id, now_ms],
        )?;
        tx.commit()?;
        Ok(())
    }

    /// The episode-id ranges of a job's shards, by shard id, with whether each is done.
    pub fn shards(&self, job_id: &str) -> Result<Vec<(Range<u64>, bool)>> {
        let conn = self.conn();
        let mut st = conn.prepare(
            "SELECT episode_start, episode_end, state FROM shards WHERE job_id = ?1 ORDER BY shard_id",
        )?;
        let rows = st.query_map([job_id], |r| {
            Ok((
                r.get::<_, i64>(0)? as u64..r.get::<_, i64>(1)? as u64,
                r.get::<_, String>(2)? == "done",
            ))
        })?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    /// Jobs per state and the shards of open jobs by lease state, at `now_ms`.
    pub fn gauges(&self, now_ms: i64) -> Result<StoreGauges> {
        let conn = self.conn();
        let mut jobs: Vec<(JobState, u64)> = JobState::ALL.iter().map(|&s| (s, 0)).collect();
        let mut q = conn.prepare("SELECT state, COUNT(*) FROM jobs GROUP BY state")?;
        let rows = q.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)?)))?;
        for row in rows {
            let (state, n) = row?;
            if let Some(slot) = jobs.iter_mut().find(|(s, _)| s.name() == state) {
                slot.1 = n as u64;
            }
        }
        let (pending, leased, expired): (i64, i64, i64) = conn.query_row(
            "SELECT COALESCE(SUM(s.state = 'pending'), 0), \
                    COALESCE(SUM(s.state = 'leased' AND s.lease_deadline_ms > ?1), 0), \
                    COALESCE(SUM(s.state = 'leased' AND s.lease_deadline_ms <= ?1), 0) \
             FROM shards s JOIN jobs j ON j.job_id = s.job_id \
             WHERE j.state IN ('queued', 'running')",
            [now_ms],
            |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)),
        )?;
        Ok(StoreGauges {
            jobs,
            shards_pending: pending as u64,
            shards_leased: leased as u64,
            shards_expired: expired as u64,
        })
    }

    /// Counts that must not change when a request is refused (tests of bad input).
    pub fn row_counts(&self) -> Result<(u64, u64)> {
        let conn = self.conn();
        let jobs: i64 = conn.query_row("SELECT COUNT(*) FROM jobs", [], |r| r.get(0))?;
        let shards: i64 = conn.query_row("SELECT COUNT(*) FROM shards", [], |r| r.get(0))?;
        Ok((jobs as u64, shards as u64))
    }
}

/// Split `0..episodes` into contiguous ranges of at most `per_shard` ids.
/// Mark an open (queued or running) job failed with `error`; whether it was open.
fn fail_open(conn: &Connection, job_id: &str, error: &str, now_ms: i64) -> rusqlite::Result<bool> {
    let n = conn.execute(
        "UPDATE jobs SET state = 'failed', error = ?2, updated_ms = ?3 \
         WHERE job_id = ?1 AND state IN ('queued', 'running')",
        params![job_id, error, now_ms],
    )?;
    Ok(n == 1)
}

pub fn split_episodes(episodes: u64, per_shard: u64) -> Vec<Range<u64>> {
    let per = per_shard.max(1);
    (0..episodes.div_ceil(per))
        .map(|i| i * per..((i + 1) * per).min(episodes))
        .collect()
}

#[cfg(test)]
mod tests;
