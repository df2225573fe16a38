//! Graph files: typed spec, loading with positions, semantic checks, JSON Schema.
//!
//! `dexflow check FILE...` is [`check_file`]: [`load_file_partial`] followed by [`check()`]. The
//! loader keeps every node and top-level field that loads when others do not, and the checker
//! runs on that partial graph, so one run reports every error of both, each as a [`Diagnostic`]
//! with file, line and column, sorted by position. [`load_file`] / [`load_str`] accept only a
//! graph free of loading errors. A node's `config_file:` is read by the loader; its errors
//! name the config file, line and column.
pub mod check;
pub mod diagnostic;
pub mod load;
pub mod schema;
pub mod spec;
pub mod yaml;

pub use check::{
    CheckedGraph, CheckedNode, LOCAL_HOST, MAX_RATE_HZ, MIN_RATE_HZ, check, check_file, check_str,
};
pub use diagnostic::{Diagnostic, render_diagnostics};
pub use load::{
    ConfigFile, LoadedGraph, MAX_FILE_BYTES, load_file, load_file_partial, load_str,
    load_str_partial,
};
pub use schema::{graph_schema, graph_schema_text, write_graph_schema};
pub use spec::*;
