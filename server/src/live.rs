//! The live streams' fan-out: the messages the WebSocket clients receive, and the hub they
//! subscribe to. The pump (`pump`) sends into it; the sockets (`api::live`)
//! forward from it.
//!
//! The fan-out is a `tokio::sync::broadcast` channel: each message is serialised once and shared;
//! a client that falls behind loses the oldest messages (it is told how many), and nothing a client
//! does reaches the control thread, which only ever writes into its own ring.
use std::sync::Arc;
use tokio::sync::broadcast;

/// One message of the live streams.
#[derive(Debug)]
pub enum LiveMsg {
    /// A JSON text message about a scan (`None`: the robot while idle).
    /// Shared text: every client's copy is a reference count, not a new string.
    Text {
        scan_id: Option<i64>,
        json: axum::extract::ws::Utf8Bytes,
    },
    /// An ultrasound frame as PNG (preceded by its `frame` text message).
    Binary {
        scan_id: i64,
        bytes: axum::body::Bytes,
    },
}

/// The broadcast side of the live streams.
#[derive(Clone)]
pub struct LiveHub {
    tx: broadcast::Sender<Arc<LiveMsg>>,
}

impl LiveHub {
    /// `capacity` messages are kept for slow clients (256 ≈ 5 s at 50 Hz).
    pub fn new(capacity: usize) -> Self {
        let (tx, _) = broadcast::channel(capacity);
        LiveHub { tx }
    }

    pub fn send(&self, msg: LiveMsg) {
        // No receiver is not an error: nobody is watching.
        let _ = self.tx.send(Arc::new(msg));
    }

    pub fn subscribe(&self) -> broadcast::Receiver<Arc<LiveMsg>> {
        self.tx.subscribe()
    }

    pub fn receivers(&self) -> usize {
        self.tx.receiver_count()
    }
}
