//! Which stage transitions are legal: the state machine's one rule.

pub use crate::domain::Stage;
use crate::error::{Error, Result};

/// Ok when `from → to` is legal: the next stage, or FAILED from a
/// non-terminal stage.
pub fn check_transition(from: Stage, to: Stage) -> Result<()> {
    let legal = from.next() == Some(to) || (to == Stage::Failed && !from.is_terminal());
    if legal {
        Ok(())
    } else {
        Err(Error::FailedPrecondition(format!(
            "round cannot go from {} to {}",
            from.name(),
            to.name()
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_forward_by_one_or_to_failed() {
        for (i, &from) in Stage::ALL.iter().enumerate() {
            for (j, &to) in Stage::ALL.iter().enumerate() {
                let legal = i < 7 && (j == i + 1 || to == Stage::Failed);
                assert_eq!(
                    check_transition(from, to).is_ok(),
                    legal,
                    "{from:?} -> {to:?}"
                );
            }
        }
    }

    #[test]
    fn stored_values_round_trip() {
        for stage in Stage::ALL {
            assert_eq!(Stage::from_db(stage.to_db()), Some(stage));
        }
        assert_eq!(Stage::from_db(0), None);
    }
}
