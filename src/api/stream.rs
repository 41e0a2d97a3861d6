//! Long-lived responses: the MJPEG stream and the WebSocket. Both are bounded in number,
//! in all and from one address, rate-limited, and end when the service shuts down. A
//! WebSocket client is pinged and dropped when nothing (a pong, any frame) came from it
//! for `server.ws_liveness_s`; a stream client whose socket takes nothing for
//! `server.write_timeout_s` is dropped with its connection (`server`'s write timer).

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Extension, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use tokio::sync::broadcast::error::RecvError;
use tokio::time::MissedTickBehavior;

use super::error::{ApiError, ErrorBody};
use super::guard::ConnInfo;
use super::routes::state_of;
use super::server::ServerConfig;
use super::types::StateResponse;
use crate::service::events::Event;
use crate::service::Core;

/// Which bounded kind of long-lived client a slot is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum SlotKind {
    WebSocket,
    Stream,
}

impl SlotKind {
    fn counter(self, core: &Core) -> &AtomicUsize {
        match self {
            SlotKind::WebSocket => &core.ws_clients,
            SlotKind::Stream => &core.stream_clients,
        }
    }
}

/// The stream and WebSocket clients of each address (the totals are the service's, in
/// [`Core`]). One per router.
#[derive(Debug, Default)]
pub struct Slots {
    by_client: Mutex<HashMap<(SlotKind, IpAddr), usize>>,
}

/// A taken client slot, given back when dropped, however the client ends: the stream or
/// the session finishing, the response dropped unsent, or an upgrade that never completes
/// (the handshake reset before the 101: the upgrade callback is dropped without running).
struct ClientSlot {
    core: Arc<Core>,
    kind: SlotKind,
    /// The address's count, when the request came with one.
    client: Option<(Arc<Slots>, IpAddr)>,
    /// Whether the total (`Core`'s counter) was taken.
    counted: bool,
}

impl ClientSlot {
    /// Takes a slot if fewer than the configured maxima are taken, in all and from `ip`.
    fn take(
        core: &Arc<Core>,
        s: &ServerConfig,
        slots: &Arc<Slots>,
        ip: Option<IpAddr>,
        kind: SlotKind,
    ) -> Result<ClientSlot, ApiError> {
        let (max, per_client, what, key) = match kind {
            SlotKind::WebSocket => {
                (s.max_ws_clients, s.max_ws_clients_per_client, "WebSocket", "server.max_ws_clients_per_client")
            }
            SlotKind::Stream => (
                s.max_stream_clients,
                s.max_stream_clients_per_client,
                "stream",
                "server.max_stream_clients_per_client",
            ),
        };
        let client = match ip {
            Some(ip) => {
                let ip = ip.to_canonical();
                let mut by = slots.by_client.lock().expect("client slots");
                if by.get(&(kind, ip)).copied().unwrap_or(0) >= per_client {
                    return Err(ApiError::new(
                        StatusCode::TOO_MANY_REQUESTS,
                        "too_many_clients",
                        format!(
                            "{per_client} {what} clients are connected from your address ({key}); close one and retry"
                        ),
                    ));
                }
                *by.entry((kind, ip)).or_default() += 1;
                Some((slots.clone(), ip))
            }
            None => None,
        };
        // From here on, dropping the slot gives the address's count back.
        let mut slot = ClientSlot { core: core.clone(), kind, client, counted: false };
        if kind.counter(core).fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| (n < max).then_some(n + 1)).is_err()
        {
            return Err(ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                "too_many_clients",
                format!("{max} {what} clients are connected already (the limit); close one and retry"),
            ));
        }
        slot.counted = true;
        Ok(slot)
    }
}

impl Drop for ClientSlot {
    fn drop(&mut self) {
        if self.counted {
            self.kind.counter(&self.core).fetch_sub(1, Ordering::SeqCst);
        }
        if let Some((slots, ip)) = &self.client {
            let mut by = slots.by_client.lock().expect("client slots");
            if let Some(n) = by.get_mut(&(self.kind, *ip)) {
                *n -= 1;
                if *n == 0 {
                    by.remove(&(self.kind, *ip));
                }
            }
        }
    }
}

const BOUNDARY: &str = "gazeframe";

/// Live MJPEG (multipart/x-mixed-replace), as browsers and Home Assistant's MJPEG camera
/// read it.
#[utoipa::path(get, path = "/stream.mjpg", tag = "camera",
    responses(
        (status = 200, description = "multipart/x-mixed-replace; boundary=gazeframe, one JPEG per part",
            content_type = "multipart/x-mixed-replace", body = Vec<u8>),
        (status = 429, description = "Too many stream clients", body = ErrorBody),
    ))]
pub async fn mjpeg(
    State(core): State<Arc<Core>>,
    Extension(server): Extension<Arc<ServerConfig>>,
    Extension(slots): Extension<Arc<Slots>>,
    conn: Option<Extension<ConnInfo>>,
) -> Result<Response, ApiError> {
    let slot = ClientSlot::take(&core, &server, &slots, conn.map(|c| c.peer.ip()), SlotKind::Stream)?;
    let period = Duration::from_secs_f64(1.0 / server.stream_fps);
    let frames = core.camera.watch();
    let shutdown = core.shutdown.clone();
    struct St {
        frames: tokio::sync::watch::Receiver<crate::service::actors::camera::CameraState>,
        shutdown: tokio::sync::watch::Receiver<bool>,
        tick: tokio::time::Interval,
        last_seq: Option<u64>,
        // Dropped with the stream (client gone, or shutdown): gives the slot back.
        _slot: ClientSlot,
    }
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
    let st = St { frames, shutdown, tick, last_seq: None, _slot: slot };
    let stream = futures_util::stream::unfold(st, |mut st| async move {
        loop {
            tokio::select! {
                _ = st.tick.tick() => {}
                _ = crate::service::stopped(&mut st.shutdown) => return None,
            }
            let latest = st.frames.borrow_and_update().latest.clone();
            let Some(c) = latest else { continue };
            if st.last_seq == Some(c.frame.seq) {
                // No new frame yet: wait for one rather than resend.
                tokio::select! {
                    r = st.frames.changed() => if r.is_err() { return None },
                    _ = crate::service::stopped(&mut st.shutdown) => return None,
                }
                continue;
            }
            st.last_seq = Some(c.frame.seq);
            let jpeg = c.jpeg();
            let head = format!("--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\n\r\n", jpeg.len());
            let mut part = Vec::with_capacity(head.len() + jpeg.len() + 2);
            part.extend_from_slice(head.as_bytes());
            part.extend_from_slice(&jpeg);
            part.extend_from_slice(b"\r\n");
            return Some((Ok::<_, std::io::Error>(Bytes::from(part)), st));
        }
    });
    Ok((
        [
            (header::CONTENT_TYPE, format!("multipart/x-mixed-replace; boundary={BOUNDARY}")),
            (header::CACHE_CONTROL, "no-store".to_string()),
        ],
        Body::from_stream(stream),
    )
        .into_response())
}

/// What the WebSocket sends: the state at a steady rate, and every event.
#[derive(Debug, Serialize, utoipa::ToSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum WsMessage {
    State {
        state: Box<StateResponse>,
    },
    Event {
        event: Event,
    },
    /// The client fell behind and missed this many events.
    Lagged {
        missed: u64,
    },
}

/// WebSocket: `{"type":"state",...}` at `server.ws_state_hz` and `{"type":"event",...}`
/// for looks, PB updates, trials, training and devices going offline or online.
#[utoipa::path(get, path = "/ws", tag = "state",
    responses(
        (status = 101, description = "Switching to the WebSocket protocol; messages are WsMessage JSON", body = WsMessage),
        (status = 400, description = "Not a WebSocket request", body = ErrorBody),
        (status = 429, description = "Too many WebSocket clients", body = ErrorBody),
    ))]
pub async fn ws(
    State(core): State<Arc<Core>>,
    Extension(server): Extension<Arc<ServerConfig>>,
    Extension(slots): Extension<Arc<Slots>>,
    conn: Option<Extension<ConnInfo>>,
    upgrade: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let upgrade = upgrade.map_err(|e| {
        ApiError::new(StatusCode::BAD_REQUEST, "websocket_required", format!("connect with a WebSocket client: {e}"))
    })?;
    let slot = ClientSlot::take(&core, &server, &slots, conn.map(|c| c.peer.ip()), SlotKind::WebSocket)?;
    // The slot moves into the callback: if the upgrade fails, axum drops the callback
    // unrun, and the slot with it.
    Ok(upgrade.max_message_size(64 * 1024).on_upgrade(move |socket| async move {
        let _slot = slot;
        session(core, &server, socket).await;
    }))
}

/// Sends `m`, giving up at `deadline` (a client that takes nothing is not alive).
async fn send(socket: &mut WebSocket, m: &WsMessage, deadline: tokio::time::Instant) -> bool {
    match serde_json::to_string(m) {
        Ok(text) => send_message(socket, Message::Text(text.into()), deadline).await,
        Err(_) => true,
    }
}

async fn send_message(socket: &mut WebSocket, m: Message, deadline: tokio::time::Instant) -> bool {
    matches!(tokio::time::timeout_at(deadline, socket.send(m)).await, Ok(Ok(())))
}

async fn session(core: Arc<Core>, server: &ServerConfig, mut socket: WebSocket) {
    let mut events = core.events.subscribe();
    let mut shutdown = core.shutdown.clone();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / server.ws_state_hz));
    tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
    // Liveness: a ping at a third of the deadline; anything from the client (browsers answer
    // pings by themselves) moves the deadline on.
    let liveness = Duration::from_secs_f64(server.ws_liveness_s);
    let mut ping = tokio::time::interval(liveness / 3);
    ping.set_missed_tick_behavior(MissedTickBehavior::Delay);
    ping.reset();
    let mut alive_until = tokio::time::Instant::now() + liveness;
    loop {
        let ok = tokio::select! {
            _ = tick.tick() => {
                send(&mut socket, &WsMessage::State { state: Box::new(state_of(&core)) }, alive_until).await
            }
            e = events.recv() => match e {
                Ok(event) => send(&mut socket, &WsMessage::Event { event }, alive_until).await,
                Err(RecvError::Lagged(missed)) => send(&mut socket, &WsMessage::Lagged { missed }, alive_until).await,
                Err(RecvError::Closed) => false,
            },
            _ = ping.tick() => send_message(&mut socket, Message::Ping(Bytes::new()), alive_until).await,
            m = socket.recv() => match m {
                // Clients only listen; anything they send other than a close is ignored, but
                // shows they are there.
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => false,
                Some(Ok(_)) => {
                    alive_until = tokio::time::Instant::now() + liveness;
                    true
                }
            },
            _ = tokio::time::sleep_until(alive_until) => {
                tracing::debug!("dropping a WebSocket client silent for {} s", liveness.as_secs_f64());
                false
            }
            _ = crate::service::stopped(&mut shutdown) => {
                let _ = socket.send(Message::Close(None)).await;
                false
            }
        };
        if !ok {
            return;
        }
    }
}
