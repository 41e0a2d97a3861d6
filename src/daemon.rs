//! The daemon as a whole: the service's tasks plus the HTTP server on one address, with
//! an orderly stop (streams end, motion stops, the brain flushes, threads are joined).

use std::net::SocketAddr;
use std::sync::Arc;

use tokio::sync::oneshot;

use crate::api::{bind, serve, ServeError};
use crate::config::Config;
use crate::service::{Core, Service, ServiceParts};

/// A running daemon.
pub struct Daemon {
    /// The address it listens on (the real port when the configuration said 0).
    pub addr: SocketAddr,
    service: Service,
    stop_tx: oneshot::Sender<()>,
    server: tokio::task::JoinHandle<Result<(), ServeError>>,
    /// The MQTT task (`[mqtt]`): ends at shutdown after publishing `offline`.
    mqtt: Option<tokio::task::JoinHandle<()>>,
    /// The webhooks' outbox and the chat bots' state (`Integrations`), and their tasks
    /// (delivery, Telegram's long polling, watch notices): end at shutdown.
    integrations: Arc<crate::integrations::Integrations>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

/// The daemon's base URL: `server.public_url`, else its address (the host name where it
/// listens on every address).
fn public_base(cfg: &crate::config::ServerConfig, addr: SocketAddr) -> String {
    match &cfg.public_url {
        Some(u) => u.trim_end_matches('/').to_string(),
        None if addr.ip().is_unspecified() => format!("http://{}:{}", crate::integrations::host_name(), addr.port()),
        None => format!("http://{addr}"),
    }
}

impl Daemon {
    /// Binds `cfg.server.bind` (refusing a non-loopback address without a token), starts
    /// the service on `parts` and serves the API. Must be called inside a tokio runtime.
    pub async fn start(cfg: Config, parts: ServiceParts) -> Result<Daemon, ServeError> {
        let listener = bind(&cfg.server).await?;
        let addr = listener.local_addr()?;
        // A webhook outbox that cannot be written would lose events: refuse to start.
        let ints_cfg = cfg.integrations();
        crate::integrations::webhooks::Outbox::preflight(&ints_cfg).map_err(|e| ServeError::Config(e.to_string()))?;
        // The outbox taps the events before the service can send one.
        let events = crate::service::events::Events::new();
        let integrations = Arc::new(crate::integrations::Integrations::open(ints_cfg, &events));
        let service = Service::start_with_events(&cfg, parts, crate::service::timing::Timing::Real, events);
        let core = service.core();
        let _ = core.public_base.set(public_base(&cfg.server, addr));
        let tasks = integrations.start(&core);
        let mqtt_cfg = &integrations.cfg.mqtt;
        let mqtt =
            mqtt_cfg.enabled().then(|| tokio::spawn(crate::integrations::mqtt::run(core.clone(), mqtt_cfg.clone())));
        tokio::spawn(async move {
            match crate::service::brain::bootstrap::ensure_model(core).await {
                Ok(_) => {}
                Err(crate::service::ServiceError::ShuttingDown) => {
                    tracing::info!(
                        "the first start's recording or training ends with the daemon; it goes on at the next start"
                    )
                }
                Err(e) => tracing::error!("could not get a model ready: {e}"),
            }
        });
        let trigger = service.shutdown_trigger();
        let (stop_tx, stop_rx) = oneshot::channel::<()>();
        let server = tokio::spawn(serve(listener, service.core(), cfg.server, integrations.clone(), async move {
            let _ = stop_rx.await;
            // Streams and WebSockets end on the service's signal, so the server can drain.
            trigger();
        }));
        Ok(Daemon { addr, service, stop_tx, server, mqtt, integrations, tasks })
    }

    /// The service's handles.
    pub fn core(&self) -> Arc<Core> {
        self.service.core()
    }

    /// The base URL, e.g. `http://127.0.0.1:8080`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Stops serving, stops the arm, flushes the brain and joins every task.
    pub async fn stop(self) -> Result<(), ServeError> {
        let _ = self.stop_tx.send(());
        let served = match self.server.await {
            Ok(r) => r,
            Err(e) => Err(ServeError::Io(std::io::Error::other(e.to_string()))),
        };
        if let Some(m) = self.mqtt {
            let _ = m.await;
        }
        self.service.shutdown().await;
        // Delivery and the chat tasks end on the service's shutdown signal; then the outbox
        // writes the service's last events (the actors' own among them) and ends.
        for t in self.tasks {
            let _ = t.await;
        }
        self.integrations.shutdown().await;
        served
    }
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
pub async fn termination() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}
