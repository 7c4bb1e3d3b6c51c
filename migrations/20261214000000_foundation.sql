-- Foundation schema: robots, artifact store (content-addressed, chunked),
-- rounds (persisted state machine) and leased work items.
-- Times are Unix seconds. Artifact kinds and round stages are the numeric
-- values of the parl.v1 enums ArtifactKind and RoundStage.

-- A registered robot. Only the SHA-256 of its bearer token is stored.
CREATE TABLE robots (
    id           INTEGER PRIMARY KEY,
    name         TEXT    NOT NULL,
    token_sha256 BLOB    NOT NULL UNIQUE,
    created_at   INTEGER NOT NULL
);

-- One upload of some content. 'staging' while chunks arrive (resumable),
-- 'committed' once validated; a committed upload's chunks are the stored
-- content of its blob. robot_id NULL = uploaded by an operator.
CREATE TABLE uploads (
    id          INTEGER PRIMARY KEY,
    robot_id    INTEGER REFERENCES robots(id),
    kind        INTEGER NOT NULL,
    round_id    INTEGER NOT NULL,
    sha256      TEXT    NOT NULL,
    total_size  INTEGER NOT NULL,
    received    INTEGER NOT NULL DEFAULT 0,
    state       TEXT    NOT NULL CHECK (state IN ('staging', 'committed')),
    created_at  INTEGER NOT NULL,
    updated_at  INTEGER NOT NULL
);
-- At most one unfinished upload per (uploader, content, kind, round).
CREATE UNIQUE INDEX uploads_staging_key
    ON uploads (ifnull(robot_id, 0), sha256, kind, round_id) WHERE state = 'staging';

-- Content bytes, at most 1 MiB per row, at their byte offset.
CREATE TABLE upload_chunks (
    upload_id   INTEGER NOT NULL REFERENCES uploads(id) ON DELETE CASCADE,
    byte_offset INTEGER NOT NULL,
    data        BLOB    NOT NULL,
    PRIMARY KEY (upload_id, byte_offset)
);

-- Stored content, once per SHA-256: points at the committed upload holding it.
CREATE TABLE blobs (
    sha256     TEXT    PRIMARY KEY,
    size       INTEGER NOT NULL,
    upload_id  INTEGER NOT NULL UNIQUE REFERENCES uploads(id),
    created_at INTEGER NOT NULL
);

-- A visible artifact: a reference to a blob by an uploader, for a round, as a
-- kind. robot_id NULL = made by the cloud or an operator.
CREATE TABLE artifacts (
    id         INTEGER PRIMARY KEY,
    sha256     TEXT    NOT NULL REFERENCES blobs(sha256),
    kind       INTEGER NOT NULL,
    round_id   INTEGER NOT NULL,
    robot_id   INTEGER REFERENCES robots(id),
    created_at INTEGER NOT NULL
);
CREATE UNIQUE INDEX artifacts_ref_key ON artifacts (sha256, kind, round_id, ifnull(robot_id, 0));
CREATE INDEX artifacts_by_robot ON artifacts (robot_id, round_id);

-- A round and its current stage; config is the RoundConfig as JSON.
CREATE TABLE rounds (
    id             INTEGER PRIMARY KEY,
    stage          INTEGER NOT NULL,
    config_json    TEXT    NOT NULL,
    failure_reason TEXT    NOT NULL DEFAULT '',
    created_at     INTEGER NOT NULL,
    updated_at     INTEGER NOT NULL
);

-- Every stage change of a round, in order.
CREATE TABLE round_transitions (
    id         INTEGER PRIMARY KEY,
    round_id   INTEGER NOT NULL REFERENCES rounds(id),
    from_stage INTEGER NOT NULL,
    to_stage   INTEGER NOT NULL,
    reason     TEXT    NOT NULL,
    at         INTEGER NOT NULL
);

CREATE TABLE round_participants (
    round_id  INTEGER NOT NULL REFERENCES rounds(id),
    robot_id  INTEGER NOT NULL REFERENCES robots(id),
    joined_at INTEGER NOT NULL,
    PRIMARY KEY (round_id, robot_id)
);

-- Work for robots. robot_id NULL = any participant of the round. A leased
-- item whose lease_expires_at has passed is offered again.
CREATE TABLE work_items (
    id               INTEGER PRIMARY KEY,
    round_id         INTEGER NOT NULL REFERENCES rounds(id),
    stage            INTEGER NOT NULL,
    kind             INTEGER NOT NULL,
    robot_id         INTEGER REFERENCES robots(id),
    sub_round        INTEGER NOT NULL DEFAULT 0,
    inputs_json      TEXT    NOT NULL DEFAULT '[]',
    params_json      TEXT    NOT NULL DEFAULT '{}',
    state            TEXT    NOT NULL CHECK (state IN ('pending', 'leased', 'done', 'failed')),
    lease_owner      INTEGER REFERENCES robots(id),
    lease_expires_at INTEGER,
    attempts         INTEGER NOT NULL DEFAULT 0,
    max_attempts     INTEGER NOT NULL,
    lease_ms         INTEGER NOT NULL,
    outputs_json     TEXT    NOT NULL DEFAULT '[]',
    result_json      TEXT    NOT NULL DEFAULT '{}',
    failure_reason   TEXT    NOT NULL DEFAULT '',
    created_at       INTEGER NOT NULL,
    updated_at       INTEGER NOT NULL
);
CREATE INDEX work_items_offer ON work_items (round_id, state);

-- Inputs of work items, so the visibility check is one indexed lookup.
CREATE TABLE work_inputs (
    work_id INTEGER NOT NULL REFERENCES work_items(id),
    sha256  TEXT    NOT NULL,
    PRIMARY KEY (work_id, sha256)
);
CREATE INDEX work_inputs_by_sha ON work_inputs (sha256);

-- Labels answered by robots, with provenance.
CREATE TABLE labels (
    id          INTEGER PRIMARY KEY,
    work_id     INTEGER NOT NULL REFERENCES work_items(id),
    round_id    INTEGER NOT NULL REFERENCES rounds(id),
    robot_id    INTEGER NOT NULL REFERENCES robots(id),
    image_set   TEXT    NOT NULL,
    frame_index INTEGER NOT NULL,
    torque      REAL    NOT NULL,
    created_at  INTEGER NOT NULL,
    UNIQUE (work_id, robot_id, frame_index)
);
