//! Graph files: typed spec, loading with positions, semantic checks, JSON Schema.
//!
//! `dexflow check FILE...` is [`load_file`] followed by [`check`]; both report every error they
//! can find at once, each as a [`Diagnostic`] with file, line and column.
pub mod check;
pub mod diagnostic;
pub mod load;
pub mod schema;
pub mod spec;
pub mod yaml;

pub use check::{CheckedGraph, CheckedNode, LOCAL_HOST, check, check_file};
pub use diagnostic::{Diagnostic, render_diagnostics};
pub use load::{LoadedGraph, MAX_FILE_BYTES, load_file, load_str};
pub use schema::{graph_schema, graph_schema_text, write_graph_schema};
pub use spec::*;
