//! How the binaries end: an error is one line on stderr, `error: <what>: <cause>: <cause>`,
//! and a non-zero exit code.
//!
//! `fn main() -> anyhow::Result<()>` prints anyhow's multi-line report (a `Caused by:` block,
//! a backtrace under `RUST_BACKTRACE`), and a panic prints its message, a note and possibly a
//! backtrace. A user who passed a wrong file wants the file and the problem, once: scripts
//! and tests can then read the last line of stderr as the reason.

use std::process::ExitCode;

/// The whole of a binary's `main`: [`crate::start`], then `body`; an error is one line on
/// stderr and exit code 1, a panic one line and Rust's exit code 101.
pub fn main(body: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    run(|| {
        crate::start().map_err(|e| anyhow::anyhow!("building the CPU thread pool: {e}"))?;
        body()
    })
}

/// [`main`] with [`crate::start_inference`]: the evaluation and registration binaries.
pub fn main_inference(body: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    run(|| {
        crate::start_inference()
            .map_err(|e| anyhow::anyhow!("building the CPU thread pool: {e}"))?;
        body()
    })
}

/// [`main`] without [`crate::start`] (for a tool that keeps the default allocator settings
/// and thread pool).
pub fn run(body: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    one_line_panics();
    match body() {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {}", one_line(&error));
            ExitCode::FAILURE
        }
    }
}

/// The error and its causes on one line, `a: b: c`. A cause whose text its parent already
/// contains (a `#[error("data: {0}")]` wrapper that is also the `source`) is not repeated, and
/// a message of several lines (TOML's caret diagnostics) is joined with `; `.
pub fn one_line(error: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in error.chain() {
        let text = flatten(&cause.to_string());
        if text.is_empty() || line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}

/// `text` with its lines trimmed and joined by `; `, without the lines that hold only a
/// diagnostic's gutter or carets (`|`, `^`) or a printed matrix's corners.
fn flatten(text: &str) -> String {
    let lines: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| l.chars().any(|c| !matches!(c, '|' | '^' | '-' | ' ' | '┌' | '┐' | '└' | '┘')))
        .collect();
    lines.join("; ")
}

/// Makes a panic print `error: internal error: <message> (at <file>:<line>)` on one line.
/// `RUST_BACKTRACE=full` keeps Rust's own hook, with its backtrace, for debugging.
fn one_line_panics() {
    if std::env::var_os("RUST_BACKTRACE").is_some_and(|v| v == "full") {
        return;
    }
    std::panic::set_hook(Box::new(|info| {
        let payload = info.payload();
        let message = payload
            .downcast_ref::<&str>()
            .map(|s| (*s).to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "panic".into());
        let at = info.location().map(|l| format!(" (at {}:{})", l.file(), l.line()));
        eprintln!("error: internal error: {}{}", flatten(&message), at.unwrap_or_default());
    }));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn causes_are_joined_once_on_one_line() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file");
        let error = anyhow::Error::new(io).context("x/model.bpk").context("loading x");
        assert_eq!(one_line(&error), "loading x: x/model.bpk: No such file");
        // a wrapper that prints its source is not followed by the source again
        let inner = anyhow::anyhow!("bad pointer");
        let error = inner.context("checkpoint x: bad pointer");
        assert_eq!(one_line(&error), "checkpoint x: bad pointer");
        let toml =
            "TOML parse error at line 3\n  |\n3 | sede = 3\n  | ^^^^\nunknown field `sede`\n";
        let error = anyhow::anyhow!(toml).context("config a.toml");
        assert_eq!(
            one_line(&error),
            "config a.toml: TOML parse error at line 3; 3 | sede = 3; unknown field `sede`"
        );
    }
}
