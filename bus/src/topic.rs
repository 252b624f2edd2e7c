//! Typed topics: a [`Sender`] encodes and puts one message type; a [`Receiver`] takes frames
//! off a subscription and decodes them, counting and logging the ones that fail (the
//! "decode, count, warn, continue" rule of ARCHITECTURE.md, written once).

use std::marker::PhantomData;
use std::time::{Duration, Instant};

use proto::Message;
use tracing::warn;
use zenoh::Wait;
use zenoh::handlers::{FifoChannelHandler, RingChannelHandler};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::sample::Sample;

use crate::BusError;
use crate::error::zenoh_err;

/// How a [`Sender`] delivers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Qos {
    /// Block on a full queue instead of dropping (every data topic; a status may drop).
    pub block: bool,
    /// Highest priority, sent at once without batching (the A2A intents of a step).
    pub interactive: bool,
}

impl Qos {
    /// Reliable data: blocks rather than drops.
    pub const RELIABLE: Qos = Qos {
        block: true,
        interactive: false,
    };
    /// A step's intents: reliable, highest priority, express.
    pub const INTENT: Qos = Qos {
        block: true,
        interactive: true,
    };
    /// A periodic status that may be dropped under load (the next one replaces it).
    pub const DROPPABLE: Qos = Qos {
        block: false,
        interactive: false,
    };
}

/// How a [`Receiver`] queues what arrived and was not read yet.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Queue {
    /// Every frame, in order, up to this many (the transport waits when it is full).
    Fifo(usize),
    /// Only the newest this many (older ones are overwritten): for statuses.
    Latest(usize),
}

/// A message encoded once, to be put and also kept (e.g. served to joining actors).
pub struct Encoded<M> {
    bytes: Vec<u8>,
    _m: PhantomData<fn(M)>,
}

impl<M: Message> Encoded<M> {
    /// Encode `m` with [`proto::encode`].
    pub fn new(m: &M) -> Result<Self, BusError> {
        Ok(Self {
            bytes: proto::encode(m)?,
            _m: PhantomData,
        })
    }

    /// The frame.
    pub fn bytes(&self) -> &[u8] {
        &self.bytes
    }
}

/// A typed publisher.
pub struct Sender<M> {
    pub(crate) publisher: Publisher<'static>,
    pub(crate) _m: PhantomData<fn(M)>,
}

impl<M: Message> Sender<M> {
    /// Encode and put `m`.
    pub fn put(&self, m: &M) -> Result<(), BusError> {
        let bytes = proto::encode(m)?;
        self.put_bytes(bytes)
    }

    /// Put a message encoded earlier.
    pub fn put_encoded(&self, frame: &Encoded<M>) -> Result<(), BusError> {
        self.put_bytes(frame.bytes.clone())
    }

    fn put_bytes(&self, bytes: Vec<u8>) -> Result<(), BusError> {
        self.publisher
            .put(bytes)
            .wait()
            .map_err(zenoh_err("publishing"))
    }
}

pub(crate) enum Inner {
    Fifo(Subscriber<FifoChannelHandler<Sample>>),
    Ring(Subscriber<RingChannelHandler<Sample>>),
}

/// One frame as it arrived, not decoded yet (a receiver that stages input keeps these).
pub struct Frame {
    sample: Sample,
}

impl Frame {
    /// The key it was published under.
    pub fn key(&self) -> &str {
        self.sample.key_expr().as_str()
    }

    /// Payload size in bytes.
    pub fn len(&self) -> usize {
        self.sample.payload().len()
    }

    /// Whether the payload is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A message and the key it came under.
pub struct Delivery<M> {
    /// The key it was published under.
    pub key: String,
    /// The decoded, validated message.
    pub msg: M,
}

/// What waiting on a [`Receiver`] gave.
pub enum Next<M> {
    /// A message arrived.
    Msg(Delivery<M>),
    /// Nothing (valid) arrived in time.
    Timeout,
    /// The subscription is closed (the session went away).
    Closed,
}

/// A typed subscriber; bad frames are counted in [`Receiver::decode_errors`], logged, skipped.
pub struct Receiver<M> {
    inner: Inner,
    decode_errors: u64,
    _m: PhantomData<fn() -> M>,
}

impl<M: Message> Receiver<M> {
    pub(crate) fn new(inner: Inner) -> Self {
        Self {
            inner,
            decode_errors: 0,
            _m: PhantomData,
        }
    }

    /// Frames that failed to decode or validate so far.
    pub fn decode_errors(&self) -> u64 {
        self.decode_errors
    }

    /// The next frame already queued, undecoded.
    pub fn try_frame(&self) -> Option<Frame> {
        let got = match &self.inner {
            Inner::Fifo(s) => s.try_recv(),
            Inner::Ring(s) => s.try_recv(),
        };
        got.ok().flatten().map(|sample| Frame { sample })
    }

    /// Wait up to `timeout` for a frame, undecoded; `Err` when the subscription is closed.
    pub fn frame_timeout(&self, timeout: Duration) -> Result<Option<Frame>, BusError> {
        let got = match &self.inner {
            Inner::Fifo(s) => s.recv_timeout(timeout),
            Inner::Ring(s) => s.recv_timeout(timeout),
        };
        got.map(|s| s.map(|sample| Frame { sample }))
            .map_err(|e| BusError::Zenoh {
                what: "receiving",
                message: e.to_string(),
            })
    }

    /// Decode a frame of this topic; a bad one is counted, logged with its key and `None`.
    pub fn decode(&mut self, frame: &Frame) -> Option<M> {
        match proto::decode::<M>(&frame.sample.payload().to_bytes()) {
            Ok(m) => Some(m),
            Err(e) => {
                self.decode_errors += 1;
                warn!(key = %frame.key(), error = %e, "dropped a bad {}", M::NAME);
                None
            }
        }
    }

    /// The next valid message already queued (bad frames before it are skipped).
    pub fn try_next(&mut self) -> Option<Delivery<M>> {
        while let Some(frame) = self.try_frame() {
            if let Some(msg) = self.decode(&frame) {
                return Some(Delivery {
                    key: frame.key().to_string(),
                    msg,
                });
            }
        }
        None
    }

    /// Wait up to `timeout` for the next valid message.
    pub fn next_timeout(&mut self, timeout: Duration) -> Next<M> {
        let start = Instant::now();
        loop {
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Next::Timeout;
            }
            match self.frame_timeout(left) {
                Ok(Some(frame)) => {
                    if let Some(msg) = self.decode(&frame) {
                        return Next::Msg(Delivery {
                            key: frame.key().to_string(),
                            msg,
                        });
                    }
                }
                Ok(None) => return Next::Timeout,
                Err(e) => {
                    warn!(error = %e, "{} subscription closed", M::NAME);
                    return Next::Closed;
                }
            }
        }
    }
}
