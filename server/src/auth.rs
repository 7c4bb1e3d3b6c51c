//! Bearer tokens: 256 random bits handed to a robot once, stored only as their
//! SHA-256, so a leaked database does not leak credentials.

use rand::RngCore;
use sha2::{Digest, Sha256};
use tonic::metadata::MetadataMap;

use crate::error::{Error, Result};
use crate::store::Store;

pub use crate::domain::RobotId;

/// A fresh token (64 lowercase hex chars) and the hash to store.
pub fn new_token() -> (String, [u8; 32]) {
    let mut bits = [0u8; 32];
    rand::rng().fill_bytes(&mut bits);
    let token = hex::encode(bits);
    let hash = token_hash(&token);
    (token, hash)
}

/// The stored form of a token.
pub fn token_hash(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

/// The token in `authorization: Bearer <token>`.
pub fn bearer(metadata: &MetadataMap) -> Result<&str> {
    let value = metadata
        .get(parl_proto::AUTHORIZATION)
        .ok_or(Error::Unauthenticated("missing authorization metadata"))?;
    let value = value
        .to_str()
        .map_err(|_| Error::Unauthenticated("authorization is not ASCII"))?;
    let token = value
        .strip_prefix("Bearer ")
        .ok_or(Error::Unauthenticated(
            "authorization must be `Bearer <token>`",
        ))?
        .trim();
    if token.is_empty() {
        return Err(Error::Unauthenticated("empty bearer token"));
    }
    Ok(token)
}

/// The robot whose token the request carries.
pub async fn authenticate_robot(store: &Store, metadata: &MetadataMap) -> Result<RobotId> {
    let hash = token_hash(bearer(metadata)?);
    store
        .find_robot_by_token(&hash)
        .await?
        .ok_or(Error::Unauthenticated("unknown token"))
}

/// Checks the admin token; compares hashes so timing says nothing about it.
pub fn authenticate_admin(admin_token_hash: &[u8; 32], metadata: &MetadataMap) -> Result<()> {
    let given = token_hash(bearer(metadata)?);
    let differ = given
        .iter()
        .zip(admin_token_hash)
        .fold(0u8, |acc, (a, b)| acc | (a ^ b));
    if differ == 0 {
        Ok(())
    } else {
        Err(Error::Unauthenticated("unknown admin token"))
    }
}

/// Checks an enrollment key, in constant time over hashes.
pub fn check_enrollment_key(expected_hash: &[u8; 32], given: &str) -> Result<()> {
    let given = token_hash(given);
    let differ = given
        .iter()
        .zip(expected_hash)
        .fold(0u8, |acc, (a, b)| acc | (a ^ b));
    if differ == 0 {
        Ok(())
    } else {
        Err(Error::Unauthenticated("wrong enrollment key"))
    }
}

/// Longest robot name, characters.
pub const MAX_ROBOT_NAME_CHARS: usize = 128;

/// Registers a robot admitted by `given_key`: the configured static key, or
/// a created key with a use left (consumed in the same transaction as the
/// insert, so a refused registration consumes nothing). Returns the robot
/// and its new token. The name is checked before any use is consumed.
pub async fn enroll(
    store: &Store,
    static_key_hash: &[u8; 32],
    given_key: &str,
    name: &str,
) -> Result<(RobotId, String)> {
    let name = name.trim();
    if name.is_empty() || name.chars().count() > MAX_ROBOT_NAME_CHARS {
        return Err(Error::InvalidArgument(format!(
            "robot name must be 1-{MAX_ROBOT_NAME_CHARS} characters"
        )));
    }
    let (token, hash) = new_token();
    if check_enrollment_key(static_key_hash, given_key).is_ok() {
        return Ok((store.insert_robot(name, &hash).await?, token));
    }
    if given_key.is_empty() {
        return Err(Error::Unauthenticated("wrong enrollment key"));
    }
    match store
        .insert_robot_with_key(&token_hash(given_key), name, &hash)
        .await?
    {
        Some(robot) => Ok((robot, token)),
        None => Err(Error::Unauthenticated(
            "wrong, used up, expired or revoked enrollment key",
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_256_bits_and_distinct() {
        let (a, ha) = new_token();
        let (b, _) = new_token();
        assert_eq!(a.len(), 64);
        assert_ne!(a, b);
        assert_eq!(token_hash(&a), ha);
    }

    #[test]
    fn bearer_parsing() {
        let mut md = MetadataMap::new();
        assert!(bearer(&md).is_err());
        md.insert("authorization", "Basic abc".parse().expect("ascii"));
        assert!(bearer(&md).is_err());
        md.insert("authorization", "Bearer abc".parse().expect("ascii"));
        assert_eq!(bearer(&md).expect("ok"), "abc");
    }
}
