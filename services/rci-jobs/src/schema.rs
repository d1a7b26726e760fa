//! Schema migrations, applied in order; `PRAGMA user_version` counts those applied.

use rusqlite::Connection;

use crate::{Result, StoreError};

/// Append-only: never edit a migration that has shipped, add the next one.
pub(crate) const MIGRATIONS: &[&str] = &[
    // 1: jobs, shards, actors
    "CREATE TABLE jobs (
        job_id      TEXT PRIMARY KEY,
        kind        TEXT NOT NULL,
        spec_json   TEXT NOT NULL,
        state       TEXT NOT NULL CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
        stage       TEXT NOT NULL,
        env         TEXT NOT NULL,
        method      TEXT NOT NULL,
        seed        INTEGER NOT NULL,
        episodes    INTEGER NOT NULL,
        output_path TEXT,
        error       TEXT,
        created_ms  INTEGER NOT NULL,
        updated_ms  INTEGER NOT NULL
    );
    CREATE TABLE shards (
        job_id            TEXT NOT NULL REFERENCES jobs (job_id),
        shard_id          INTEGER NOT NULL,
        episode_start     INTEGER NOT NULL,
        episode_end       INTEGER NOT NULL,
        state             TEXT NOT NULL CHECK (state IN ('pending', 'leased', 'done')),
        attempt           INTEGER NOT NULL,
        actor_id          TEXT,
        lease_deadline_ms INTEGER,
        episodes          INTEGER,
        steps             INTEGER,
        completed_by      TEXT,
        PRIMARY KEY (job_id, shard_id)
    );
    CREATE INDEX shards_by_state ON shards (state, job_id);
    CREATE TABLE actors (
        actor_id      TEXT PRIMARY KEY,
        name          TEXT NOT NULL,
        registered_ms INTEGER NOT NULL,
        last_seen_ms  INTEGER NOT NULL
    );",
    // 2: a job's result (e.g. the learner's training report), JSON
    "ALTER TABLE jobs ADD COLUMN result_json TEXT;",
];

pub(crate) const VERSION: i64 = MIGRATIONS.len() as i64;

pub(crate) fn migrate(conn: &mut Connection) -> Result<()> {
    let found: i64 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
    if found > VERSION {
        return Err(StoreError::TooNew {
            found,
            supported: VERSION,
        });
    }
    for (i, sql) in MIGRATIONS.iter().enumerate().skip(found as usize) {
        let tx = conn.transaction()?;
        tx.execute_batch(sql)?;
        tx.pragma_update(None, "user_version", i as i64 + 1)?;
        tx.commit()?;
    }
    Ok(())
}
