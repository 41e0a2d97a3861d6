//! The HTTP API: an axum router over the service's [`Core`], versioned under `/api/v1`,
//! with its OpenAPI document generated from the handlers (`/api/v1/openapi.json`), the
//! control page at `/`, and the middleware every request passes: metrics, the protocol's
//! edges (`guard::edge_layer`: one Host, decodable paths, the body deadline, `Connection:
//! close` on early answers), the request policy (`guard`: Host, Origin, CORS, content
//! type), bearer-token auth, body limit and per-request timeout. `server` is the bounded
//! HTTP/1.1 loop under it all.

pub mod client;
pub mod error;
pub mod guard;
pub mod integrations;
pub mod routes;
pub mod server;
pub mod stream;
pub mod types;
pub mod web;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{header, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::{Json, Router};
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::service::Core;
use error::ApiError;

/// The API's version prefix.
pub const PREFIX: &str = crate::service::API_PREFIX;

#[derive(OpenApi)]
#[openapi(
    info(title = "gaze", description = "Points a camera on a low-cost, low-rigidity robot arm where a sentence says."),
    components(schemas(error::ErrorBody, crate::service::events::Event)),
    modifiers(&BearerAuth),
    tags(
        (name = "view", description = "Open-vocabulary view control"),
        (name = "views", description = "Presets and privacy mode"),
        (name = "arm", description = "Direct motion"),
        (name = "camera", description = "Frames"),
        (name = "pb", description = "The parametric bias"),
        (name = "training", description = "Trials, training and models"),
        (name = "jobs", description = "Background work"),
        (name = "state", description = "State, health, metrics, events"),
        (name = "simulator", description = "Only when the arm is simulated"),
        (name = "integrations", description = "Outbound webhooks"),
        (name = "memory", description = "The visual memory: where and when things were seen"),
    )
)]
struct ApiDoc;

struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        let components = doc.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

/// Routes that a per-request timeout applies to (everything but the streams).
fn bounded_routes() -> OpenApiRouter<Arc<Core>> {
    OpenApiRouter::new()
        .routes(routes!(routes::look))
        .routes(routes!(routes::pose))
        .routes(routes!(routes::explore))
        .routes(routes!(routes::stop))
        .routes(routes!(routes::state))
        .routes(routes!(routes::snapshot))
        .routes(routes!(routes::look_snapshot))
        .routes(routes!(routes::looks))
        .routes(routes!(routes::auth))
        .routes(routes!(routes::pb))
        .routes(routes!(routes::pb_reset))
        .routes(routes!(routes::start_trial, routes::trials))
        .routes(routes!(routes::train))
        .routes(routes!(routes::job))
        .routes(routes!(routes::cancel_job))
        .routes(routes!(routes::models))
        .routes(routes!(routes::activate))
        .routes(routes!(routes::rollback))
        .routes(routes!(routes::retrain))
        .routes(routes!(routes::healthz))
        .routes(routes!(routes::metrics))
        .routes(routes!(routes::sim_state, routes::set_sim_state))
        .routes(routes!(routes::presets, routes::save_preset))
        .routes(routes!(routes::go_preset))
        .routes(routes!(routes::turn))
        .routes(routes!(routes::rename_preset, routes::delete_preset))
        .routes(routes!(routes::preset_thumbnail))
        .routes(routes!(routes::privacy, routes::set_privacy))
        .routes(routes!(routes::watches, routes::add_watch))
        .routes(routes!(routes::cancel_watch))
        .routes(routes!(routes::watch_snapshot))
        .routes(routes!(routes::patrols, routes::add_patrol))
        .routes(routes!(routes::patrol, routes::delete_patrol))
        .routes(routes!(routes::run_patrol))
        .routes(routes!(routes::patrol_snapshots))
        .routes(routes!(routes::patrol_snapshot))
        .routes(routes!(routes::live, routes::set_live))
        .routes(routes!(routes::memory, routes::forget_memory))
        .routes(routes!(routes::memory_status))
        .routes(routes!(routes::memory_thumbnail))
        .routes(routes!(routes::memory_go))
        .routes(routes!(integrations::webhooks))
        .routes(routes!(integrations::retry))
}

fn stream_routes() -> OpenApiRouter<Arc<Core>> {
    OpenApiRouter::new().routes(routes!(stream::mjpeg)).routes(routes!(stream::ws))
}

/// The OpenAPI document of every route under `/api/v1`.
pub fn openapi() -> utoipa::openapi::OpenApi {
    let (_, doc) = OpenApiRouter::<Arc<Core>>::with_openapi(ApiDoc::openapi())
        .nest(PREFIX, bounded_routes().merge(stream_routes()))
        .split_for_parts();
    doc
}

/// The app, with the server's connection counts for `/metrics` when it has them. Panics on
/// an invalid request policy (`server.public_url`, `allowed_hosts`, `allowed_origins`), which
/// `Config::validate` and [`checked_bind`] refuse first.
/// `integrations`: the webhooks' and chat bots' state their routes read.
pub fn router(
    core: Arc<Core>,
    server: Arc<server::ServerConfig>,
    integrations: Arc<crate::integrations::Integrations>,
    connections: Option<Arc<server::Connections>>,
) -> Router {
    let timeout = Duration::from_secs_f64(server.request_timeout_s);
    let policy = Arc::new(guard::Policy::from_config(&server).expect("server config was validated"));
    let edge = guard::Edge::from_config(&server);
    let bounded = bounded_routes().layer(middleware::from_fn_with_state(timeout, timeout_layer));
    let (api, doc) =
        OpenApiRouter::with_openapi(ApiDoc::openapi()).nest(PREFIX, bounded.merge(stream_routes())).split_for_parts();
    let doc = Arc::new(doc);
    let mut app = Router::new()
        .merge(api)
        .route(&format!("{PREFIX}/openapi.json"), axum::routing::get(move || async move { Json(doc.as_ref().clone()) }))
        // The chat hooks under the request timeout too (and, as every route, the body deadline).
        .route(&format!("{PREFIX}/hooks/telegram"), bounded_post(crate::integrations::chat::telegram::hook, timeout))
        .route(&format!("{PREFIX}/hooks/slack"), bounded_post(crate::integrations::chat::slack::hook, timeout))
        .route(&format!("{PREFIX}/hooks/discord"), bounded_post(crate::integrations::chat::discord::hook, timeout))
        .route("/", axum::routing::get(web::index))
        .route("/index.html", axum::routing::get(web::index))
        .route(&format!("{}{{name}}", web::STATIC), axum::routing::get(web::asset))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(server.clone(), auth_layer))
        .layer(DefaultBodyLimit::max(server.body_limit_bytes))
        .layer(middleware::from_fn_with_state(policy, guard::guard_layer))
        .layer(middleware::from_fn_with_state(edge, guard::edge_layer))
        .layer(middleware::from_fn_with_state(core.clone(), metrics_layer))
        .layer(axum::Extension(Arc::new(stream::Slots::default())))
        .layer(axum::Extension(integrations))
        .layer(axum::Extension(server));
    if let Some(c) = connections {
        app = app.layer(axum::Extension(c));
    }
    app.with_state(core)
}

/// A POST route under the per-request timeout.
fn bounded_post<H, T>(handler: H, timeout: Duration) -> axum::routing::MethodRouter<Arc<Core>>
where
    H: axum::handler::Handler<T, Arc<Core>>,
    T: 'static,
{
    axum::routing::post(handler).layer(middleware::from_fn_with_state(timeout, timeout_layer))
}

async fn not_found(method: Method, uri: axum::http::Uri) -> ApiError {
    ApiError::not_found(format!("no route {method} {}; the API is described at {PREFIX}/openapi.json", uri.path()))
}

async fn method_not_allowed(method: Method, uri: axum::http::Uri) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!("{} does not take {method}; see {PREFIX}/openapi.json", uri.path()),
    )
}

async fn timeout_layer(State(limit): State<Duration>, req: Request, next: Next) -> Response {
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(r) => r,
        Err(_) => ApiError::new(
            StatusCode::REQUEST_TIMEOUT,
            "request_timeout",
            format!("the request took longer than {:.0} s", limit.as_secs_f64()),
        )
        .into_response(),
    }
}

/// The method as a metric label: the standard ones as they are, anything else `other`, so
/// that invented methods cannot grow the series without bound.
fn method_label(m: &Method) -> &'static str {
    match *m {
        Method::GET => "GET",
        Method::HEAD => "HEAD",
        Method::POST => "POST",
        Method::PUT => "PUT",
        Method::DELETE => "DELETE",
        Method::PATCH => "PATCH",
        Method::OPTIONS => "OPTIONS",
        Method::CONNECT => "CONNECT",
        Method::TRACE => "TRACE",
        _ => "other",
    }
}

async fn metrics_layer(State(core): State<Arc<Core>>, req: Request, next: Next) -> Response {
    let method = method_label(req.method());
    // The route as declared (`/api/v1/jobs/{id}`), never the path as sent.
    let route =
        req.extensions().get::<MatchedPath>().map(|p| p.as_str().to_string()).unwrap_or_else(|| "unmatched".into());
    let start = Instant::now();
    let resp = next.run(req).await;
    core.metrics.request(method, &route, resp.status().as_u16(), start.elapsed().as_secs_f64());
    resp
}

/// Compares a secret in time that depends on neither where it differs nor how long the
/// given one is: both are hashed first (SHA-256) and the digests compared in full.
fn same_secret(given: &str, expected: &str) -> bool {
    use sha2::{Digest, Sha256};
    let (a, b) = (Sha256::digest(given.as_bytes()), Sha256::digest(expected.as_bytes()));
    a.iter().zip(b.iter()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The `access_token` of a query string, URL-decoded (the control page encodes it) and
/// trimmed as the header's is.
fn query_token(query: &str) -> Option<String> {
    form_urlencoded::parse(query.as_bytes()).find(|(k, _)| k == "access_token").map(|(_, v)| v.trim().to_string())
}

/// The credentials of an `Authorization: Bearer <token>` value; the scheme's name is
/// case-insensitive (RFC 7235 §2.1), the token trimmed.
fn bearer(value: &str) -> Option<&str> {
    let value = value.trim_start();
    let (scheme, rest) = value.split_at(value.find([' ', '\t'])?);
    scheme.eq_ignore_ascii_case("bearer").then(|| rest.trim()).filter(|t| !t.is_empty())
}

/// The token a request carries: `Authorization: Bearer`, or for a read `?access_token=`.
fn request_token(headers: &axum::http::HeaderMap, query: Option<&str>, read: bool) -> Option<String> {
    let header_token =
        headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).and_then(bearer).map(str::to_string);
    header_token.or_else(|| if read { query.and_then(query_token) } else { None })
}

/// With a token configured, every request needs it, reads included unless the owner
/// opened them (`server.public_reads`); `/healthz`, `/auth` (which checks a token itself)
/// and the page's files never do. GET requests may pass it as `?access_token=` for clients
/// that cannot set headers (an `<img>` tag, a browser's WebSocket, Home Assistant's MJPEG
/// camera).
async fn auth_layer(State(server): State<Arc<server::ServerConfig>>, req: Request, next: Next) -> Response {
    let Some(token) = server.token.as_deref() else { return next.run(req).await };
    let path = req.uri().path();
    let read = matches!(*req.method(), Method::GET | Method::HEAD);
    // The chat hooks verify their platform's signature themselves (`integrations::chat`).
    let public = path == format!("{PREFIX}/healthz")
        || path == format!("{PREFIX}/auth")
        || web::is_page(path)
        || is_chat_hook(path);
    if public || (read && !server.reads_need_token()) {
        return next.run(req).await;
    }
    match request_token(req.headers(), req.uri().query(), read) {
        Some(t) if same_secret(&t, token) => next.run(req).await,
        Some(_) => ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", "the bearer token is wrong").into_response(),
        None => ApiError::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "this endpoint needs the daemon's token: send Authorization: Bearer <token>",
        )
        .into_response(),
    }
}

/// The chat platforms' hooks (`/api/v1/hooks/{telegram,slack,discord}`): signed by the
/// platform, not by the daemon's token, and Slack's are forms, not JSON.
pub fn is_chat_hook(path: &str) -> bool {
    path.strip_prefix(PREFIX)
        .and_then(|p| p.strip_prefix("/hooks/"))
        .is_some_and(|p| matches!(p, "telegram" | "slack" | "discord"))
}

/// Errors starting the server.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("refusing to listen on {0} without a token: anyone on the network could move the arm. Set server.token (GAZE_SERVER__TOKEN, or GAZE_SERVER__TOKEN_FILE naming a file that holds it) or bind to 127.0.0.1")]
    NoToken(SocketAddr),
    #[error("server.bind \"{0}\" is not an address like 127.0.0.1:8080")]
    BadAddress(String),
    #[error("cannot listen on {addr}: {source}")]
    Bind { addr: SocketAddr, source: std::io::Error },
    #[error("invalid [server] configuration: {0}")]
    Config(String),
    #[error("server failed: {0}")]
    Io(#[from] std::io::Error),
}

/// The address to bind, refusing a non-loopback address without a token and an invalid
/// request policy.
pub fn checked_bind(cfg: &server::ServerConfig) -> Result<SocketAddr, ServeError> {
    let addr: SocketAddr = cfg.bind.parse().map_err(|_| ServeError::BadAddress(cfg.bind.clone()))?;
    guard::Policy::from_config(cfg).map_err(ServeError::Config)?;
    cfg.check_token().map_err(ServeError::Config)?;
    if !addr.ip().is_loopback() && cfg.token.is_none() {
        return Err(ServeError::NoToken(addr));
    }
    Ok(addr)
}

/// Binds the configured address (after [`checked_bind`]).
pub async fn bind(cfg: &server::ServerConfig) -> Result<tokio::net::TcpListener, ServeError> {
    let addr = checked_bind(cfg)?;
    tokio::net::TcpListener::bind(addr).await.map_err(|source| ServeError::Bind { addr, source })
}

/// Serves the app on `listener` until `shutdown` resolves, then lets open requests finish
/// (streams and WebSockets end on the service's shutdown signal). The connection limits and
/// timeouts of `[server]` apply (see [`server`]).
pub async fn serve(
    listener: tokio::net::TcpListener,
    core: Arc<Core>,
    server: server::ServerConfig,
    integrations: Arc<crate::integrations::Integrations>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    for w in server.warnings() {
        tracing::warn!("{w}");
    }
    let conns = Arc::new(server::Connections::new(&server));
    let server = Arc::new(server);
    let app = router(core, server.clone(), integrations, Some(conns.clone()));
    server::run(listener, app, conns, &server, shutdown).await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn secrets_compare_whole() {
        assert!(same_secret("s3cret-token", "s3cret-token"));
        assert!(!same_secret("s3cret-toke", "s3cret-token"));
        assert!(!same_secret("s3cret-tokeN", "s3cret-token"));
        assert!(!same_secret("", "s3cret-token"));
    }

    #[test]
    fn query_tokens_are_url_decoded_and_trimmed() {
        assert_eq!(query_token("a=1&access_token=ab%2Bc%2F%3D%3D").as_deref(), Some("ab+c/=="));
        assert_eq!(query_token("access_token=x").as_deref(), Some("x"));
        assert_eq!(query_token("access_token=%20x%20").as_deref(), Some("x"));
        assert_eq!(query_token("access_token=+x+").as_deref(), Some("x"), "+ is a space in a query");
        assert_eq!(query_token("other=1"), None);
    }

    #[test]
    fn the_bearer_scheme_is_case_insensitive() {
        for v in ["Bearer tok", "bearer tok", "BEARER tok", "BeArEr   tok  ", "  Bearer\ttok"] {
            assert_eq!(bearer(v), Some("tok"), "{v:?}");
        }
        for v in ["Basic tok", "Bearertok", "tok", "Bearer", "Bearer  ", ""] {
            assert_eq!(bearer(v), None, "{v:?}");
        }
    }

    #[test]
    fn invented_methods_share_one_label() {
        assert_eq!(method_label(&Method::from_bytes(b"XM0001").unwrap()), "other");
        assert_eq!(method_label(&Method::POST), "POST");
    }
}
