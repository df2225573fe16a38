//! Errors in graph files, each with the file, line and column it points at and, where it is
//! knowable, what would have been accepted there.

use std::fmt;
use std::path::{Path, PathBuf};

/// One error found in a graph file.
///
/// `Display` renders it the way compilers do, so editors and terminals can jump to it:
///
/// ```
/// use dexflow_runtime::graph::Diagnostic;
///
/// let d = Diagnostic::new("graphs/x.yaml", (12, 7), "unknown field `rate`")
///     .with_help("expected one of `operator`, `exe`");
/// assert_eq!(
///     d.to_string(),
///     "graphs/x.yaml:12:7: error: unknown field `rate`\n  help: expected one of `operator`, `exe`"
/// );
/// ```
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Diagnostic {
    /// The graph file, as it was named to the loader.
    pub file: PathBuf,
    /// Line, 1-based.
    pub line: usize,
    /// Column, 1-based, counted in characters.
    pub col: usize,
    /// What is wrong.
    pub message: String,
    /// What would be accepted, or how to fix it.
    pub help: Option<String>,
}

impl Diagnostic {
    /// A diagnostic at `(line, col)` of `file`, without help.
    pub fn new(
        file: impl AsRef<Path>,
        (line, col): (usize, usize),
        message: impl Into<String>,
    ) -> Self {
        Self {
            file: file.as_ref().to_path_buf(),
            line,
            col,
            message: message.into(),
            help: None,
        }
    }

    /// Adds the help line.
    #[must_use]
    pub fn with_help(mut self, help: impl Into<String>) -> Self {
        self.help = Some(help.into());
        self
    }

    /// Sets the help line when there is one.
    #[must_use]
    pub fn with_optional_help(mut self, help: Option<String>) -> Self {
        self.help = help;
        self
    }
}

impl fmt::Display for Diagnostic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}:{}:{}: error: {}",
            self.file.display(),
            self.line,
            self.col,
            self.message
        )?;
        if let Some(help) = &self.help {
            write!(f, "\n  help: {help}")?;
        }
        Ok(())
    }
}

impl std::error::Error for Diagnostic {}

/// Renders diagnostics one after the other, each followed by a newline.
///
/// ```
/// use dexflow_runtime::graph::{Diagnostic, render_diagnostics};
///
/// let all = [Diagnostic::new("g.yaml", (1, 1), "a"), Diagnostic::new("g.yaml", (2, 3), "b")];
/// assert_eq!(render_diagnostics(&all), "g.yaml:1:1: error: a\ng.yaml:2:3: error: b\n");
/// ```
pub fn render_diagnostics(diagnostics: &[Diagnostic]) -> String {
    let mut out = String::new();
    for d in diagnostics {
        out.push_str(&d.to_string());
        out.push('\n');
    }
    out
}

/// Sorts by position so that a file's errors read top to bottom, and drops exact repeats.
pub(crate) fn sort_diagnostics(diagnostics: &mut Vec<Diagnostic>) {
    diagnostics.sort_by(|a, b| {
        (&a.file, a.line, a.col, &a.message).cmp(&(&b.file, b.line, b.col, &b.message))
    });
    diagnostics.dedup();
}

/// `` `a`, `b`, `c` ``, or `none` for an empty list.
pub(crate) fn backticked<S: AsRef<str>>(items: impl IntoIterator<Item = S>) -> String {
    let list: Vec<String> = items
        .into_iter()
        .map(|s| format!("`{}`", s.as_ref()))
        .collect();
    if list.is_empty() {
        "none".to_owned()
    } else {
        list.join(", ")
    }
}

/// The candidate closest to `word`, when it is close enough to be a likely typo: a candidate
/// equal but for case, else one that `word` begins (`rate` for `rate_hz`), else the nearest by
/// edit distance.
pub(crate) fn closest<'a>(
    word: &str,
    candidates: impl IntoIterator<Item = &'a str>,
) -> Option<&'a str> {
    let candidates: Vec<&str> = candidates.into_iter().collect();
    if let Some(c) = candidates.iter().find(|c| c.eq_ignore_ascii_case(word)) {
        return Some(c);
    }
    if word.chars().count() >= 3
        && let Some(c) = candidates
            .iter()
            .filter(|c| c.starts_with(word))
            .min_by_key(|c| (c.len(), **c))
    {
        return Some(c);
    }
    let limit = (word.chars().count() / 3).max(2);
    candidates
        .into_iter()
        .map(|c| (edit_distance(word, c), c))
        .filter(|&(d, _)| d <= limit)
        .min()
        .map(|(_, c)| c)
}

/// Levenshtein distance over characters.
pub(crate) fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    let mut cur = vec![0; b.len() + 1];
    for (i, ca) in a.chars().enumerate() {
        cur[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let substitute = prev[j] + usize::from(ca != cb);
            cur[j + 1] = substitute.min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edit_distance_counts_single_edits() {
        assert_eq!(edit_distance("kitten", "sitting"), 3);
        assert_eq!(edit_distance("", "abc"), 3);
        assert_eq!(edit_distance("same", "same"), 0);
        assert_eq!(
            closest("capture.sim_pos", ["capture.sim_pose", "sink.log"]),
            Some("capture.sim_pose")
        );
        assert_eq!(closest("xyz", ["capture.sim_pose"]), None);
        assert_eq!(closest("rate", ["rt", "rate_hz"]), Some("rate_hz"));
        assert_eq!(closest("RT", ["rt", "rate_hz"]), Some("rt"));
    }

    #[test]
    fn display_without_help_is_one_line() {
        let d = Diagnostic::new("a.yaml", (3, 4), "bad");
        assert_eq!(d.to_string(), "a.yaml:3:4: error: bad");
    }
}
