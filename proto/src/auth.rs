//! Shared-token authentication: with a token, every call carries
//! `authorization: Bearer <token>`, compared in constant time on the server.
//! The token is never logged (its `Debug` is redacted).

use std::path::Path;
use std::sync::Arc;

use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use tonic::metadata::MetadataValue;
use tonic::{Request, Status};

/// A shared secret.
#[derive(Clone)]
pub struct BearerToken(Arc<str>);

impl std::fmt::Debug for BearerToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("BearerToken(<redacted>)")
    }
}

/// Why a token file was refused.
#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    /// The file could not be read.
    #[error("token file {file}: {source}")]
    Read {
        /// The file.
        file: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Empty, or not a valid header value.
    #[error("token file {file}: {problem}")]
    Invalid {
        /// The file.
        file: String,
        /// What is wrong.
        problem: TokenProblem,
    },
}

/// What is wrong with a token's text.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TokenProblem {
    /// No characters.
    #[error("the token is empty")]
    Empty,
    /// A space, a control character or a non-ASCII one.
    #[error("the token must be visible ASCII without spaces")]
    NotVisibleAscii,
}

impl BearerToken {
    /// Reads a token file (surrounding whitespace trimmed).
    pub fn from_file(path: &Path) -> Result<BearerToken, TokenError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| TokenError::Read {
            file: file.clone(),
            source,
        })?;
        BearerToken::new(text.trim()).map_err(|problem| TokenError::Invalid { file, problem })
    }

    /// A token from its text: non-empty visible ASCII.
    pub fn new(text: &str) -> Result<BearerToken, TokenProblem> {
        if text.is_empty() {
            return Err(TokenProblem::Empty);
        }
        if !text.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(TokenProblem::NotVisibleAscii);
        }
        Ok(BearerToken(text.into()))
    }

    fn header(&self) -> MetadataValue<tonic::metadata::Ascii> {
        format!("Bearer {}", self.0)
            .parse()
            .expect("visible ASCII is a valid header value")
    }
}

/// The server side: refuses a call without the right token
/// (`UNAUTHENTICATED`); lets everything through when `expected` is `None`.
pub fn require_bearer(
    expected: Option<BearerToken>,
) -> impl FnMut(Request<()>) -> Result<Request<()>, Status> + Clone {
    move |req: Request<()>| {
        let Some(expected) = &expected else {
            return Ok(req);
        };
        let given = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match given {
            Some(g) if digests_match(g, &expected.0) => Ok(req),
            Some(_) => Err(Status::unauthenticated("wrong bearer token")),
            None => Err(Status::unauthenticated(
                "missing `authorization: Bearer` token",
            )),
        }
    }
}

/// Compares SHA-256 digests (equal length) in constant time: neither the
/// token's bytes nor its length leak through timing.
fn digests_match(given: &str, expected: &str) -> bool {
    let given = Sha256::digest(given.as_bytes());
    let expected = Sha256::digest(expected.as_bytes());
    bool::from(given[..].ct_eq(&expected[..]))
}

/// The client side: adds the token to every call (nothing when `None`).
#[derive(Clone, Default)]
pub struct AttachBearer(Option<MetadataValue<tonic::metadata::Ascii>>);

impl std::fmt::Debug for AttachBearer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("AttachBearer(<redacted>)")
    }
}

/// An interceptor that sends `token` with every call.
pub fn attach_bearer(token: Option<BearerToken>) -> AttachBearer {
    AttachBearer(token.map(|t| t.header()))
}

impl tonic::service::Interceptor for AttachBearer {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(h) = &self.0 {
            req.metadata_mut().insert("authorization", h.clone());
        }
        Ok(req)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn call(token: Option<&str>) -> Request<()> {
        let mut req = Request::new(());
        if let Some(t) = token {
            req.metadata_mut()
                .insert("authorization", format!("Bearer {t}").parse().unwrap());
        }
        req
    }

    #[test]
    fn the_right_token_passes_and_others_are_unauthenticated() {
        let mut check = require_bearer(Some(BearerToken::new("s3cret").unwrap()));
        assert!(check(call(Some("s3cret"))).is_ok());
        for bad in [None, Some("s3cre"), Some("s3cret!"), Some("other")] {
            let e = check(call(bad)).unwrap_err();
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{bad:?}");
            assert!(!e.message().contains("s3cret"));
        }
        let mut open = require_bearer(None);
        assert!(open(call(None)).is_ok());
    }

    #[test]
    fn attached_tokens_pass_the_check() {
        let token = BearerToken::new("abc").unwrap();
        let mut attach = attach_bearer(Some(token.clone()));
        let mut check = require_bearer(Some(token));
        use tonic::service::Interceptor;
        assert!(check(attach.call(Request::new(())).unwrap()).is_ok());
        assert_eq!(
            format!("{:?}", BearerToken::new("abc").unwrap()),
            "BearerToken(<redacted>)"
        );
    }

    #[test]
    fn empty_or_spaced_tokens_are_refused() {
        assert_eq!(BearerToken::new("").unwrap_err(), TokenProblem::Empty);
        assert_eq!(
            BearerToken::new("a b").unwrap_err(),
            TokenProblem::NotVisibleAscii
        );
    }
}
