//! The run id: the namespace of everything a run's transports open.

/// Longest accepted run id; keeps transport names (iceoryx2 services, zenoh
/// key expressions) well inside their limits.
pub const MAX_RUN_ID_LEN: usize = 64;

/// A run id that is not 1 to [`MAX_RUN_ID_LEN`] ASCII letters, digits, `-`
/// or `_`.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("run id {0:?} is invalid: use 1 to 64 ASCII letters, digits, '-' or '_'")]
pub struct InvalidRunId(pub String);

/// A validated run id: the namespace of all of a run's services.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RunId(String);

impl RunId {
    /// Checks that `id` is 1 to [`MAX_RUN_ID_LEN`] ASCII letters, digits,
    /// `-` or `_`.
    ///
    /// # Errors
    /// [`InvalidRunId`] otherwise.
    pub fn new(id: &str) -> Result<Self, InvalidRunId> {
        let ok = !id.is_empty()
            && id.len() <= MAX_RUN_ID_LEN
            && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
        if ok { Ok(Self(id.to_owned())) } else { Err(InvalidRunId(id.to_owned())) }
    }

    /// The id as given.
    #[must_use]
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_ids_are_validated() {
        assert_eq!(RunId::new("r-1_a").unwrap().as_str(), "r-1_a");
        assert!(RunId::new(&"x".repeat(MAX_RUN_ID_LEN)).is_ok());
        for bad in ["", "a/b", "a b", "é", &"x".repeat(MAX_RUN_ID_LEN + 1)] {
            let e = RunId::new(bad).unwrap_err();
            assert_eq!(e, InvalidRunId(bad.to_owned()));
            assert!(e.to_string().contains("use 1 to 64 ASCII letters"), "{e}");
        }
    }
}
