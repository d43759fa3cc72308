//! A fault-injecting TCP link for tests: a proxy of our own between two peers that shapes
//! what it forwards (a fixed delay, seeded jitter, a bandwidth limit) and, on command or on
//! a seeded schedule, stalls, cuts or black-holes the connections through it.
//!
//! This machine's kernel has no `netem`, so delay and jitter cannot come from `tc`; a proxy
//! in user space gives them, and every fault it can play is repeatable from its seed.
//!
//! - **Shape**: each chunk read is released `delay ± jitter` after it arrived (uniform,
//!   seeded per connection and direction, never before the chunk ahead of it: a TCP stream
//!   keeps its order), then paced to `bytes_per_second`.
//! - **Stall**: nothing is read or written; the connections stay open and every byte is
//!   delivered, in order, once the stall ends (a Wi-Fi link that freezes and comes back).
//! - **Black hole**: bytes are read and thrown away in both directions, nothing is
//!   answered, and no connection is closed: the peers learn it only from their own
//!   timeouts. A stream that lost bytes cannot be resumed, so lifting a black hole closes
//!   the connections it spoiled; new ones are forwarded.
//! - **Down**: every connection is closed now, and new ones are closed as soon as they
//!   are accepted, until the link is up again (a cut cable, an access point gone).
//!
//! Every buffer is bounded: a direction holds at most [`QUEUE_CHUNKS`] chunks of at most
//! [`CHUNK_BYTES`]; when they are full the proxy stops reading, and TCP's own flow control
//! pushes back on the sender. The proxy runs on a thread and runtime of its own, so a test
//! that blocks does not stall it; dropping the [`FaultLink`] stops it and closes everything.

#![allow(clippy::unwrap_used)] // test support: a panic is the failure report

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::sync::{mpsc, watch};

/// The largest chunk read at once.
pub const CHUNK_BYTES: usize = 4 * 1024;
/// Chunks a direction of a connection holds in flight (delayed, paced or stalled).
pub const QUEUE_CHUNKS: usize = 16;
/// The kernel's socket buffers on both of the proxy's sockets. Loopback TCP grows its
/// buffers to megabytes, which would hide a slow link from the sender for tens of seconds;
/// a Wi-Fi link holds far less. With these, a connection through the proxy buffers about
/// 64 KiB in the proxy and as much again in each kernel.
pub const SOCKET_BUFFER_BYTES: u32 = 64 * 1024;
/// How long the proxy waits to reach the upstream peer for a new connection.
const UPSTREAM_CONNECT_TIMEOUT: Duration = Duration::from_secs(2);

/// How the link shapes the bytes it forwards while it is up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LinkShape {
    /// Added to every chunk's trip.
    pub delay: Duration,
    /// Each chunk's delay is `delay + u · jitter`, `u` uniform in `[-1, 1]` (floored at
    /// zero, and never earlier than the chunk ahead).
    pub jitter: Duration,
    /// Bytes per second in each direction; `None`: unlimited.
    pub bytes_per_second: Option<u64>,
}

impl LinkShape {
    /// A clean link: no delay, no limit.
    pub const CLEAN: LinkShape =
        LinkShape { delay: Duration::ZERO, jitter: Duration::ZERO, bytes_per_second: None };

    /// A link of `delay ± jitter`, unlimited.
    #[must_use]
    pub const fn delayed(delay: Duration, jitter: Duration) -> Self {
        Self { delay, jitter, bytes_per_second: None }
    }

    /// A link limited to `bytes_per_second` each way, with no added delay.
    #[must_use]
    pub const fn limited(bytes_per_second: u64) -> Self {
        Self { delay: Duration::ZERO, jitter: Duration::ZERO, bytes_per_second: Some(bytes_per_second) }
    }
}

/// What the link does with the bytes offered to it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkState {
    /// Forwards them, shaped.
    Up,
    /// Holds them: nothing read, nothing written, connections open; all delivered later.
    Stalled,
    /// Swallows them silently; lifting it closes the connections it spoiled.
    BlackHoled,
    /// Closes every connection, and every new one at once.
    Down,
}

/// One fault of a schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// From now on, shape the link so.
    Shape(LinkShape),
    /// Stall for this long, then go up.
    Stall(Duration),
    /// Black-hole for this long, then go up.
    BlackHole(Duration),
    /// Go down for this long, then up.
    Cut(Duration),
}

impl Fault {
    /// How long the fault lasts before the link is up again (zero for a new shape).
    #[must_use]
    pub fn duration(&self) -> Duration {
        match self {
            Fault::Shape(_) => Duration::ZERO,
            Fault::Stall(d) | Fault::BlackHole(d) | Fault::Cut(d) => *d,
        }
    }

    /// A short name of the fault's kind, for reports.
    #[must_use]
    pub fn kind(&self) -> &'static str {
        match self {
            Fault::Shape(_) => "shape",
            Fault::Stall(_) => "stall",
            Fault::BlackHole(_) => "black-hole",
            Fault::Cut(_) => "cut",
        }
    }
}

/// Faults at times after the schedule starts, in order.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct FaultPlan {
    /// `(start, fault)`, sorted by start; a fault ends before the next starts.
    pub steps: Vec<(Duration, Fault)>,
}

impl FaultPlan {
    /// `count` cuts spread over `over`: the `i`-th starts in the `i`-th of `count` equal
    /// slots, at a seeded point of its first half, and lasts a seeded time between
    /// `shortest` and `longest` (kept within its slot, so the link is up between cuts).
    #[must_use]
    pub fn flapping(seed: u64, count: u32, over: Duration, shortest: Duration, longest: Duration) -> Self {
        let mut random = SplitMix64::new(seed);
        let slot = over / count.max(1);
        let longest = longest.min(slot / 2).max(shortest);
        let steps = (0..count)
            .map(|i| {
                let start = slot * i + slot.mul_f64(0.5 * random.unit());
                let down = shortest + (longest - shortest).mul_f64(random.unit());
                (start, Fault::Cut(down))
            })
            .collect();
        Self { steps }
    }

    /// One fault at `at`.
    #[must_use]
    pub fn once(at: Duration, fault: Fault) -> Self {
        Self { steps: vec![(at, fault)] }
    }
}

/// A fault as it was played: when it started and ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlayedFault {
    /// The fault.
    pub fault: Fault,
    /// When it began.
    pub started: Instant,
    /// When the link was up again (equal to `started` for a new shape).
    pub ended: Instant,
}

/// Counts of what went through the link (since it started).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LinkStats {
    /// Connections accepted and forwarded upstream.
    pub connections: u64,
    /// Connections closed on arrival because the link was down, or the upstream peer
    /// could not be reached.
    pub refused: u64,
    /// Connections open now.
    pub open: u64,
    /// Bytes delivered towards the upstream peer.
    pub bytes_upstream: u64,
    /// Bytes delivered back to the connecting peer.
    pub bytes_downstream: u64,
    /// Bytes a black hole swallowed.
    pub swallowed: u64,
    /// Connections closed by a cut or a lifted black hole.
    pub closed_by_faults: u64,
}

#[derive(Default)]
struct Counters {
    connections: AtomicU64,
    refused: AtomicU64,
    open: AtomicU64,
    bytes: [AtomicU64; 2],
    swallowed: AtomicU64,
    closed_by_faults: AtomicU64,
}

/// The link's setting, watched by every connection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Control {
    shape: LinkShape,
    state: LinkState,
    /// Bumped when connections must close (a cut, a lifted black hole, shutdown).
    epoch: u64,
}

/// A running fault-injecting proxy: connect to [`FaultLink::endpoint`] instead of the
/// upstream peer.
pub struct FaultLink {
    address: SocketAddr,
    control: Arc<watch::Sender<Control>>,
    counters: Arc<Counters>,
    played: Arc<Mutex<Vec<PlayedFault>>>,
    runtime: Option<tokio::runtime::Runtime>,
    seed: u64,
}

impl FaultLink {
    /// A proxy on a free port of 127.0.0.1 that forwards to `upstream`, up and clean; its
    /// jitter is drawn from `seed`.
    ///
    /// # Panics
    /// When no port can be bound or the runtime cannot start.
    #[must_use]
    pub fn start(upstream: SocketAddr, seed: u64) -> Self {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("faultlink")
            .enable_all()
            .build()
            .unwrap();
        // Bound on the proxy's runtime (a tokio socket, to size its buffers: accepted
        // connections inherit them) and the port handed back: no `block_on`, since a test
        // may call this from inside its own runtime.
        let (bound, address) = std::sync::mpsc::channel();
        runtime.spawn(async move {
            let listener = tokio::net::TcpSocket::new_v4().and_then(|socket| {
                socket.set_recv_buffer_size(SOCKET_BUFFER_BYTES)?;
                socket.set_send_buffer_size(SOCKET_BUFFER_BYTES)?;
                socket.bind(SocketAddr::from(([127, 0, 0, 1], 0)))?;
                socket.listen(128)
            });
            let _ = bound.send(listener);
        });
        let listener = address.recv_timeout(Duration::from_secs(10)).unwrap().unwrap();
        let address = listener.local_addr().unwrap();
        let (control, _) =
            watch::channel(Control { shape: LinkShape::CLEAN, state: LinkState::Up, epoch: 0 });
        let control = Arc::new(control);
        let counters = Arc::new(Counters::default());
        let (accept_control, accept_counters) = (Arc::clone(&control), Arc::clone(&counters));
        runtime.spawn(accept_loop(listener, upstream, accept_control, accept_counters, seed));
        Self { address, control, counters, played: Arc::default(), runtime: Some(runtime), seed }
    }

    /// The proxy's port on 127.0.0.1.
    #[must_use]
    pub fn port(&self) -> u16 {
        self.address.port()
    }

    /// The Zenoh endpoint of the proxy, `tcp/127.0.0.1:PORT`.
    #[must_use]
    pub fn endpoint(&self) -> String {
        format!("tcp/{}", self.address)
    }

    /// Shapes the link from now on (bytes already in flight keep their release times).
    pub fn set_shape(&self, shape: LinkShape) {
        self.control.send_modify(|c| c.shape = shape);
    }

    /// Puts the link in `state` now.
    pub fn set_state(&self, state: LinkState) {
        set_state(&self.control, state);
    }

    /// The link's state now.
    #[must_use]
    pub fn state(&self) -> LinkState {
        self.control.borrow().state
    }

    /// Plays `plan` from now, in the background; [`FaultLink::played`] lists what it did.
    pub fn play(&self, plan: FaultPlan) {
        let (control, played) = (Arc::clone(&self.control), Arc::clone(&self.played));
        let Some(runtime) = &self.runtime else { return };
        runtime.spawn(async move {
            let start = tokio::time::Instant::now();
            for (at, fault) in plan.steps {
                tokio::time::sleep_until(start + at).await;
                let started = Instant::now();
                match fault {
                    Fault::Shape(shape) => control.send_modify(|c| c.shape = shape),
                    Fault::Stall(d) | Fault::BlackHole(d) | Fault::Cut(d) => {
                        let state = match fault {
                            Fault::Stall(_) => LinkState::Stalled,
                            Fault::BlackHole(_) => LinkState::BlackHoled,
                            _ => LinkState::Down,
                        };
                        set_state(&control, state);
                        tokio::time::sleep(d).await;
                        set_state(&control, LinkState::Up);
                    }
                }
                played.lock().unwrap().push(PlayedFault { fault, started, ended: Instant::now() });
            }
        });
    }

    /// The faults played so far, in order.
    #[must_use]
    pub fn played(&self) -> Vec<PlayedFault> {
        self.played.lock().unwrap().clone()
    }

    /// The seed the jitter is drawn from.
    #[must_use]
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// What has gone through the link.
    #[must_use]
    pub fn stats(&self) -> LinkStats {
        let c = &self.counters;
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        LinkStats {
            connections: get(&c.connections),
            refused: get(&c.refused),
            open: get(&c.open),
            bytes_upstream: get(&c.bytes[0]),
            bytes_downstream: get(&c.bytes[1]),
            swallowed: get(&c.swallowed),
            closed_by_faults: get(&c.closed_by_faults),
        }
    }
}

impl Drop for FaultLink {
    fn drop(&mut self) {
        self.control.send_modify(|c| {
            c.state = LinkState::Down;
            c.epoch += 1;
        });
        // Without waiting: a test may drop the link from inside its own runtime. Its tasks
        // (and with them every socket) are dropped as its thread stops.
        if let Some(runtime) = self.runtime.take() {
            runtime.shutdown_background();
        }
    }
}

/// Changes the state; leaving a black hole or going down closes the open connections.
fn set_state(control: &watch::Sender<Control>, state: LinkState) {
    control.send_modify(|c| {
        let closes = state == LinkState::Down || (c.state == LinkState::BlackHoled && state != c.state);
        if closes {
            c.epoch += 1;
        }
        c.state = state;
    });
}

async fn accept_loop(
    listener: TcpListener,
    upstream: SocketAddr,
    control: Arc<watch::Sender<Control>>,
    counters: Arc<Counters>,
    seed: u64,
) {
    let mut number = 0u64;
    loop {
        let Ok((downstream, _)) = listener.accept().await else {
            // Out of descriptors, say: try again shortly rather than spin.
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        };
        if control.borrow().state == LinkState::Down {
            counters.refused.fetch_add(1, Ordering::Relaxed);
            continue; // dropped: closed at once
        }
        number += 1;
        let (control, counters) = (Arc::clone(&control), Arc::clone(&counters));
        tokio::spawn(async move {
            let dial = async {
                let socket = tokio::net::TcpSocket::new_v4()?;
                socket.set_recv_buffer_size(SOCKET_BUFFER_BYTES)?;
                socket.set_send_buffer_size(SOCKET_BUFFER_BYTES)?;
                socket.connect(upstream).await
            };
            let dialled = tokio::time::timeout(UPSTREAM_CONNECT_TIMEOUT, dial).await;
            let Ok(Ok(upstream)) = dialled else {
                counters.refused.fetch_add(1, Ordering::Relaxed);
                return;
            };
            let _ = (downstream.set_nodelay(true), upstream.set_nodelay(true));
            counters.connections.fetch_add(1, Ordering::Relaxed);
            counters.open.fetch_add(1, Ordering::Relaxed);
            let epoch = control.borrow().epoch;
            let (down_read, down_write) = downstream.into_split();
            let (up_read, up_write) = upstream.into_split();
            let jitter_seed = |direction: u64| {
                SplitMix64::new(seed ^ number.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ direction)
            };
            let towards_upstream = pump(down_read, up_write, &control, &counters, 0, epoch, jitter_seed(1));
            let towards_downstream = pump(up_read, down_write, &control, &counters, 1, epoch, jitter_seed(2));
            let (a, b) = tokio::join!(towards_upstream, towards_downstream);
            if a == Ended::ByFault || b == Ended::ByFault {
                counters.closed_by_faults.fetch_add(1, Ordering::Relaxed);
            }
            counters.open.fetch_sub(1, Ordering::Relaxed);
        });
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Ended {
    /// The sender closed its side (or an I/O error ended it).
    Naturally,
    /// A cut, a lifted black hole, or the proxy stopping.
    ByFault,
}

struct Chunk {
    release: tokio::time::Instant,
    bytes: Vec<u8>,
}

/// One direction of a connection: a reader that timestamps chunks and a writer that
/// delivers them when due, joined by a bounded queue.
async fn pump(
    mut from: OwnedReadHalf,
    mut to: OwnedWriteHalf,
    control: &watch::Sender<Control>,
    counters: &Counters,
    direction: usize,
    epoch: u64,
    mut jitter: SplitMix64,
) -> Ended {
    let (queue, mut due) = mpsc::channel::<Chunk>(QUEUE_CHUNKS);
    // Both halves move into their futures: when the reader ends, its end of the queue
    // drops with it, and the writer sees the queue close.
    let reader = async move {
        let mut watch = control.subscribe();
        let mut last_release = tokio::time::Instant::now();
        let mut buffer = vec![0u8; CHUNK_BYTES];
        loop {
            let setting = *watch.borrow_and_update();
            if setting.epoch != epoch {
                return Ended::ByFault;
            }
            if setting.state == LinkState::Stalled {
                if watch.changed().await.is_err() {
                    return Ended::ByFault;
                }
                continue;
            }
            let n = tokio::select! {
                read = from.read(&mut buffer) => match read {
                    Ok(0) | Err(_) => return Ended::Naturally,
                    Ok(n) => n,
                },
                changed = watch.changed() => {
                    if changed.is_err() { return Ended::ByFault; }
                    continue;
                }
            };
            // The state may have changed while the bytes were arriving; they meet the
            // link as it is now.
            let setting = *control.borrow();
            if setting.state == LinkState::BlackHoled {
                counters.swallowed.fetch_add(n as u64, Ordering::Relaxed);
                continue;
            }
            let offset = setting.shape.jitter.as_secs_f64() * jitter.symmetric();
            let trip = Duration::from_secs_f64((setting.shape.delay.as_secs_f64() + offset).max(0.0));
            let release = (tokio::time::Instant::now() + trip).max(last_release);
            last_release = release;
            if queue.send(Chunk { release, bytes: buffer[..n].to_vec() }).await.is_err() {
                return Ended::Naturally;
            }
        }
    };
    let writer = async move {
        let mut watch = control.subscribe();
        let mut paced_until = tokio::time::Instant::now();
        while let Some(chunk) = due.recv().await {
            tokio::time::sleep_until(chunk.release).await;
            loop {
                let setting = *watch.borrow_and_update();
                if setting.epoch != epoch {
                    return Ended::ByFault;
                }
                match setting.state {
                    LinkState::Stalled => {
                        if watch.changed().await.is_err() {
                            return Ended::ByFault;
                        }
                    }
                    _ => break,
                }
            }
            let setting = *control.borrow();
            if setting.state == LinkState::BlackHoled {
                counters.swallowed.fetch_add(chunk.bytes.len() as u64, Ordering::Relaxed);
                continue;
            }
            if let Some(rate) = setting.shape.bytes_per_second.filter(|r| *r > 0) {
                let now = tokio::time::Instant::now();
                paced_until =
                    paced_until.max(now) + Duration::from_secs_f64(chunk.bytes.len() as f64 / rate as f64);
                tokio::time::sleep_until(paced_until).await;
            }
            tokio::select! {
                written = to.write_all(&chunk.bytes) => if written.is_err() { return Ended::Naturally },
                () = closed_by_fault(&mut watch, epoch) => return Ended::ByFault,
            }
            counters.bytes[direction].fetch_add(chunk.bytes.len() as u64, Ordering::Relaxed);
        }
        let _ = to.shutdown().await;
        Ended::Naturally
    };
    // The writer ends once the reader has ended (the queue closes) and it has delivered
    // what it holds, or at once on a fault; either way the connection's halves drop here.
    let (read_end, write_end) = tokio::join!(reader, writer);
    if read_end == Ended::ByFault || write_end == Ended::ByFault { Ended::ByFault } else { Ended::Naturally }
}

/// Resolves when the link's epoch moves past `epoch`.
async fn closed_by_fault(watch: &mut watch::Receiver<Control>, epoch: u64) {
    loop {
        if watch.borrow_and_update().epoch != epoch || watch.changed().await.is_err() {
            return;
        }
    }
}

/// The jitter's and the plans' seeded stream: the test kit's SplitMix64.
#[derive(Debug, Clone)]
struct SplitMix64(flotilla_testkit::FuzzRng);

impl SplitMix64 {
    fn new(seed: u64) -> Self {
        Self(flotilla_testkit::FuzzRng::new(seed))
    }

    /// Uniform in `[0, 1)`.
    fn unit(&mut self) -> f64 {
        (self.0.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `[-1, 1)`.
    fn symmetric(&mut self) -> f64 {
        2.0 * self.unit() - 1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio::net::TcpStream;

    /// An echo server on loopback: what it reads it writes back.
    async fn echo_server() -> SocketAddr {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let address = listener.local_addr().unwrap();
        tokio::spawn(async move {
            while let Ok((mut socket, _)) = listener.accept().await {
                tokio::spawn(async move {
                    let mut buffer = vec![0u8; 4096];
                    while let Ok(n) = socket.read(&mut buffer).await {
                        if n == 0 || socket.write_all(&buffer[..n]).await.is_err() {
                            break;
                        }
                    }
                });
            }
        });
        address
    }

    async fn connect(link: &FaultLink) -> TcpStream {
        TcpStream::connect(("127.0.0.1", link.port())).await.unwrap()
    }

    /// Reads exactly `n` bytes, or fails after `within`.
    async fn read_exactly(socket: &mut TcpStream, n: usize, within: Duration) -> Vec<u8> {
        let mut got = vec![0u8; n];
        tokio::time::timeout(within, socket.read_exact(&mut got)).await.expect("timed out").unwrap();
        got
    }

    /// `count` numbered 8-byte messages.
    fn numbered(count: u64) -> Vec<u8> {
        (0..count).flat_map(u64::to_le_bytes).collect()
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_delayed_jittery_link_delivers_every_byte_in_order_and_late() {
        let link = FaultLink::start(echo_server().await, 7);
        link.set_shape(LinkShape::delayed(Duration::from_millis(20), Duration::from_millis(10)));
        let mut socket = connect(&link).await;
        // Round trip: each direction delays by at least 10 ms.
        let sent = Instant::now();
        socket.write_all(b"ping").await.unwrap();
        assert_eq!(read_exactly(&mut socket, 4, Duration::from_secs(5)).await, b"ping");
        assert!(sent.elapsed() >= Duration::from_millis(20), "round trip {:?}", sent.elapsed());
        // Many small writes, each its own chunk with its own jitter: still in order.
        let payload = numbered(2000);
        for piece in payload.chunks(64) {
            socket.write_all(piece).await.unwrap();
        }
        assert_eq!(read_exactly(&mut socket, payload.len(), Duration::from_secs(20)).await, payload);
        assert_eq!(link.stats().bytes_upstream, 4 + payload.len() as u64);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_limited_link_paces_its_bytes() {
        let link = FaultLink::start(echo_server().await, 1);
        link.set_shape(LinkShape::limited(100_000));
        let mut socket = connect(&link).await;
        let payload = numbered(25_000); // 200 kB: at 100 kB/s each way, at least 2 s.
        let sent = Instant::now();
        let (mut reader, mut writer) = socket.split();
        let write = async { writer.write_all(&payload).await.unwrap() };
        let read = async {
            let mut got = vec![0u8; payload.len()];
            tokio::time::timeout(Duration::from_secs(30), reader.read_exact(&mut got))
                .await
                .unwrap()
                .unwrap();
            got
        };
        let ((), got) = tokio::join!(write, read);
        assert_eq!(got, payload);
        assert!(sent.elapsed() >= Duration::from_millis(1900), "200 kB in {:?}", sent.elapsed());
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_stall_holds_the_bytes_and_delivers_them_after() {
        let link = FaultLink::start(echo_server().await, 2);
        let mut socket = connect(&link).await;
        socket.write_all(b"before").await.unwrap();
        assert_eq!(read_exactly(&mut socket, 6, Duration::from_secs(5)).await, b"before");
        link.set_state(LinkState::Stalled);
        socket.write_all(b"during").await.unwrap();
        let mut probe = [0u8; 6];
        let early = tokio::time::timeout(Duration::from_millis(500), socket.read_exact(&mut probe)).await;
        assert!(early.is_err(), "bytes got through a stalled link");
        link.set_state(LinkState::Up);
        assert_eq!(read_exactly(&mut socket, 6, Duration::from_secs(5)).await, b"during");
        assert_eq!(link.stats().closed_by_faults, 0);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_cut_closes_the_connections_and_refuses_new_ones_until_it_ends() {
        let link = FaultLink::start(echo_server().await, 3);
        let mut socket = connect(&link).await;
        socket.write_all(b"x").await.unwrap();
        read_exactly(&mut socket, 1, Duration::from_secs(5)).await;
        link.set_state(LinkState::Down);
        let mut rest = Vec::new();
        let eof = tokio::time::timeout(Duration::from_secs(5), socket.read_to_end(&mut rest)).await;
        assert!(matches!(eof, Ok(Ok(0)) | Ok(Err(_))), "the connection stayed open through a cut: {eof:?}");
        let mut refused = connect(&link).await;
        let mut byte = [0u8; 1];
        let n = tokio::time::timeout(Duration::from_secs(5), refused.read(&mut byte)).await.unwrap();
        assert!(matches!(n, Ok(0) | Err(_)), "a new connection was forwarded while the link was down");
        link.set_state(LinkState::Up);
        let mut again = connect(&link).await;
        again.write_all(b"y").await.unwrap();
        assert_eq!(read_exactly(&mut again, 1, Duration::from_secs(5)).await, b"y");
        let stats = link.stats();
        assert_eq!((stats.refused, stats.closed_by_faults), (1, 1), "{stats:?}");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_black_hole_swallows_silently_and_lifting_it_closes_what_it_spoiled() {
        let link = FaultLink::start(echo_server().await, 4);
        let mut socket = connect(&link).await;
        link.set_state(LinkState::BlackHoled);
        socket.write_all(b"lost").await.unwrap();
        let mut probe = [0u8; 4];
        let answered = tokio::time::timeout(Duration::from_millis(500), socket.read(&mut probe)).await;
        assert!(answered.is_err(), "a black hole answered or closed: {answered:?}");
        link.set_state(LinkState::Up);
        let mut rest = Vec::new();
        let eof = tokio::time::timeout(Duration::from_secs(5), socket.read_to_end(&mut rest)).await;
        assert!(matches!(eof, Ok(Ok(0)) | Ok(Err(_))), "{eof:?}");
        assert!(rest.is_empty());
        assert_eq!(link.stats().swallowed, 4);
        let mut fresh = connect(&link).await;
        fresh.write_all(b"ok").await.unwrap();
        assert_eq!(read_exactly(&mut fresh, 2, Duration::from_secs(5)).await, b"ok");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_played_plan_is_logged() {
        let link = FaultLink::start(echo_server().await, 5);
        link.play(FaultPlan {
            steps: vec![
                (Duration::ZERO, Fault::Shape(LinkShape::delayed(Duration::from_millis(5), Duration::ZERO))),
                (Duration::from_millis(50), Fault::Cut(Duration::from_millis(100))),
            ],
        });
        tokio::time::sleep(Duration::from_millis(400)).await;
        let played = link.played();
        assert_eq!(played.len(), 2);
        assert_eq!(played[1].fault.kind(), "cut");
        assert!(played[1].ended.duration_since(played[1].started) >= Duration::from_millis(100));
        assert_eq!(link.state(), LinkState::Up);
    }

    #[test]
    fn a_flapping_plan_is_seeded_ordered_and_leaves_the_link_up_between_cuts() {
        let over = Duration::from_secs(60);
        let (short, long) = (Duration::from_millis(200), Duration::from_millis(800));
        let plan = FaultPlan::flapping(9, 50, over, short, long);
        assert_eq!(plan, FaultPlan::flapping(9, 50, over, short, long));
        assert_ne!(plan, FaultPlan::flapping(10, 50, over, short, long));
        assert_eq!(plan.steps.len(), 50);
        for pair in plan.steps.windows(2) {
            let ((a, fault), (b, _)) = (pair[0], pair[1]);
            assert!(a + fault.duration() <= b, "{pair:?}");
        }
        let (last, fault) = plan.steps[49];
        assert!(last + fault.duration() <= over);
        assert!(plan.steps.iter().all(|(_, f)| (short..=long).contains(&f.duration())));
    }
}
