//! The library's one error type.
//!
//! Every fallible function of `p2v-core` returns [`Result<T>`]. An [`Error`] carries a
//! [`ErrorKind`] (what went wrong, for programs), a one-line message (for people) and, where one
//! exists, the underlying error as its `source`.

use std::fmt;

/// What kind of failure an [`Error`] is. New kinds may be added.
#[non_exhaustive]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// Reading or writing a file failed.
    Io,
    /// A mesh file could not be parsed (truncated, garbage, wrong format).
    MeshFormat,
    /// The file is valid but uses a feature we do not support (e.g. Draco compression).
    Unsupported,
    /// The mesh parsed but cannot be tokenized (no triangles, NaN coordinates, bad indices).
    InvalidMesh,
    /// An option is out of range (resolution 0, unknown preset, ...).
    InvalidOptions,
    /// A `.p2v` token file is malformed, of another version, or inconsistent.
    TokenFormat,
    /// The work would need more memory than allowed.
    ResourceLimit,
    /// A learned model (e.g. the VAE's ONNX files) or its runtime library is missing or failed.
    Model,
    /// No GPU adapter could be used, or the GPU failed.
    Device,
}

impl fmt::Display for ErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ErrorKind::Io => "I/O error",
            ErrorKind::MeshFormat => "malformed mesh file",
            ErrorKind::Unsupported => "unsupported input",
            ErrorKind::InvalidMesh => "invalid mesh",
            ErrorKind::InvalidOptions => "invalid options",
            ErrorKind::TokenFormat => "invalid token file",
            ErrorKind::ResourceLimit => "resource limit",
            ErrorKind::Model => "model error",
            ErrorKind::Device => "GPU device error",
        })
    }
}

/// An error of `p2v-core`: a kind, a message and an optional source.
#[derive(Debug, thiserror::Error)]
#[error("{message}")]
pub struct Error {
    kind: ErrorKind,
    message: String,
    #[source]
    source: Option<Box<dyn std::error::Error + Send + Sync + 'static>>,
}

/// `Result` with the library's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// An error of `kind` with a one-line `message`.
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        Error { kind, message: message.into(), source: None }
    }

    /// An error of `kind` with a `message` and the underlying `source`.
    pub fn with_source(
        kind: ErrorKind,
        message: impl Into<String>,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        Error { kind, message: message.into(), source: Some(Box::new(source)) }
    }

    /// The same error, kind and source, with `what` before its message, as
    /// [`join_messages`] joins them (`what: message`, the file they both name said once).
    pub fn context(self, what: impl std::fmt::Display) -> Self {
        Error { message: join_messages(&what.to_string(), &self.message), ..self }
    }

    /// What kind of failure this is.
    pub fn kind(&self) -> ErrorKind {
        self.kind
    }

    /// Shorthand for an [`ErrorKind::InvalidOptions`] error.
    pub fn options(message: impl Into<String>) -> Self {
        Error::new(ErrorKind::InvalidOptions, message)
    }

    /// Shorthand for an [`ErrorKind::InvalidMesh`] error.
    pub fn mesh(message: impl Into<String>) -> Self {
        Error::new(ErrorKind::InvalidMesh, message)
    }

    /// Shorthand for an [`ErrorKind::TokenFormat`] error.
    pub fn token(message: impl Into<String>) -> Self {
        Error::new(ErrorKind::TokenFormat, message)
    }

    /// Shorthand for an [`ErrorKind::Device`] error.
    pub fn device(message: impl Into<String>) -> Self {
        Error::new(ErrorKind::Device, message)
    }

    /// An [`ErrorKind::Io`] error about `path`.
    pub fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        Error::with_source(ErrorKind::Io, format!("{}: {source}", path.display()), source)
    }
}

/// `outer: inner`, saying nothing twice: `inner` alone where `outer` is empty, `outer` alone
/// where it already ends with `inner` (this library's messages end with their source's text,
/// and an error chain printed link by link would repeat it), and `cannot read P: why` for
/// `cannot read P` and `P: why` (messages about a file begin with its path, which a caller's
/// context names too).
pub fn join_messages(outer: &str, inner: &str) -> String {
    if outer.is_empty() {
        return inner.to_owned();
    }
    if outer.ends_with(inner) {
        return outer.to_owned();
    }
    // The longest end of `outer`, from the start of a word, that `inner` begins with and
    // follows with `: `.
    let overlap = inner.rmatch_indices(": ").map(|(k, _)| k).find(|&k| {
        k > 0 && outer.ends_with(&inner[..k]) && {
            let before = &outer[..outer.len() - k];
            before.is_empty() || before.ends_with(' ')
        }
    });
    match overlap {
        Some(k) => format!("{outer}{}", &inner[k..]),
        None => format!("{outer}: {inner}"),
    }
}

/// `error` and its chain of sources on one line for people, joined by [`join_messages`], the
/// lines of a message (a parser's quoting its input) joined by one space. A source that the
/// message before it quotes as [`one_line`] makes is not said again.
pub fn chain_line(error: &(dyn std::error::Error + 'static)) -> String {
    let flat = |text: String| {
        text.lines().map(str::trim).filter(|l| !l.is_empty()).collect::<Vec<_>>().join(" ")
    };
    let mut line = flat(error.to_string());
    let mut source = error.source();
    while let Some(inner) = source {
        if !line.ends_with(&one_line(inner)) {
            line = join_messages(&line, &flat(inner.to_string()));
        }
        source = inner.source();
    }
    line
}

/// `e`'s message on one short line: parser messages quote whole input lines, tabs and all.
pub(crate) fn one_line(e: &dyn fmt::Display) -> String {
    const MAX_CHARS: usize = 200;
    let text = e.to_string();
    let mut out = String::new();
    let mut chars = 0;
    for word in text.split_whitespace() {
        if chars > 0 {
            out.push(' ');
            chars += 1;
        }
        for c in word.chars() {
            if chars == MAX_CHARS {
                out.push('…');
                return out;
            }
            out.push(c);
            chars += 1;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joined_messages_say_a_path_and_a_cause_once() {
        assert_eq!(
            join_messages("cannot read /a b/x.obj", "/a b/x.obj: no faces"),
            "cannot read /a b/x.obj: no faces"
        );
        assert_eq!(
            join_messages("x.p2v: gone (os error 2)", "gone (os error 2)"),
            "x.p2v: gone (os error 2)"
        );
        assert_eq!(
            join_messages("cannot write a.p2v", "disk full"),
            "cannot write a.p2v: disk full"
        );
        // Only a whole word overlaps: `ba.obj` is not `a.obj`.
        assert_eq!(
            join_messages("cannot read ba.obj", "a.obj: bad"),
            "cannot read ba.obj: a.obj: bad"
        );
        assert_eq!(join_messages("", "bad"), "bad");
        // A cause is dropped only where the line ends with it.
        assert_eq!(join_messages("cannot read bad.obj", "bad"), "cannot read bad.obj: bad");
        let e = Error::mesh("/m/x.obj: no faces").context("cannot read /m/x.obj");
        assert_eq!(e.to_string(), "cannot read /m/x.obj: no faces");
        assert_eq!(e.kind(), ErrorKind::InvalidMesh);
        let io = std::io::Error::other("gone");
        let e = Error::io(std::path::Path::new("/m/x.p2v"), io).context("cannot write /m/x.p2v");
        assert_eq!(chain_line(&e), "cannot write /m/x.p2v: gone");
    }

    #[test]
    fn a_chain_is_one_line_and_a_quoted_source_is_not_repeated() {
        let parser = std::io::Error::other("Line 2: bad.\n\tString: 'x\n'\n");
        let quoted = format!("/m/x.ply: bad header: {}", one_line(&parser));
        let e = Error::with_source(ErrorKind::MeshFormat, quoted, parser);
        assert_eq!(chain_line(&e), "/m/x.ply: bad header: Line 2: bad. String: 'x '");
        // Not quoted: said once, on the same line; spaces within a line are kept.
        let e = Error::with_source(ErrorKind::Io, "/a  b/x.ply", std::io::Error::other("a\nb"));
        assert_eq!(chain_line(&e), "/a  b/x.ply: a b");
    }
}
