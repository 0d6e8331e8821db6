//! Typed errors of the core; the binding crate maps them to Python exceptions.
use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum IpfnError {
    /// A shape, size or value of an argument is invalid; the message names the argument.
    #[error("{0}")]
    InvalidArgument(String),
}

pub type Result<T> = std::result::Result<T, IpfnError>;
