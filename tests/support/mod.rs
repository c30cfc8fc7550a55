//! The harness of tests/interop.rs: `spinesweep serve` as a child process whose stderr is kept (for
//! the log tests), and a minimal HTTP/1.1 client with headers of the caller's choice.
#[path = "logged_server.rs"]
pub mod server;
