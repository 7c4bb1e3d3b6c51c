-- Hardening: token revocation and limited enrollment keys.
-- Times are Unix seconds.

-- Enrollment keys created by the operator (besides the configured static
-- key). Only the key's SHA-256 is stored. A key admits at most max_uses
-- registrations, until expires_at (NULL = never) or until revoked.
CREATE TABLE enrollment_keys (
    id         INTEGER PRIMARY KEY,
    key_sha256 BLOB    NOT NULL UNIQUE,
    label      TEXT    NOT NULL DEFAULT '',
    max_uses   INTEGER NOT NULL CHECK (max_uses >= 1),
    uses       INTEGER NOT NULL DEFAULT 0 CHECK (uses >= 0 AND uses <= max_uses),
    expires_at INTEGER,
    revoked_at INTEGER,
    created_at INTEGER NOT NULL
);

-- A revoked robot's token no longer authenticates (NULL = valid).
ALTER TABLE robots ADD COLUMN revoked_at INTEGER;
-- The reason given when it was revoked.
ALTER TABLE robots ADD COLUMN revoked_reason TEXT NOT NULL DEFAULT '';
-- Which enrollment key admitted the robot (NULL = the configured static key).
ALTER TABLE robots ADD COLUMN enrollment_key_id INTEGER REFERENCES enrollment_keys(id);
