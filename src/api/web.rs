//! The control page's files (`web/`), compiled into the binary so that `gaze serve` needs
//! no web folder at run time. `server.web_dir` serves the same names from a folder instead,
//! read at each request, for working on the page without rebuilding. Only the files listed
//! here are served, whichever the source.

use std::sync::Arc;

use axum::extract::{Extension, Path};
use axum::http::header;
use axum::response::{IntoResponse, Response};

use super::error::ApiError;
use super::server::ServerConfig;

/// The page's files: name, content type, content.
const FILES: &[(&str, &str, &str)] = &[
    ("index.html", "text/html; charset=utf-8", include_str!("../../web/index.html")),
    ("style.css", "text/css; charset=utf-8", include_str!("../../web/style.css")),
    ("app.js", "text/javascript; charset=utf-8", include_str!("../../web/app.js")),
    ("api.js", "text/javascript; charset=utf-8", include_str!("../../web/api.js")),
    ("pbmap.js", "text/javascript; charset=utf-8", include_str!("../../web/pbmap.js")),
];

/// The page's own policy: scripts, styles and connections of its own origin only; images
/// also as blob (the snapshot download) and data URLs; never framed.
const CSP: &str = "default-src 'self'; img-src 'self' blob: data:; media-src 'self' blob:; \
                   connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'none'; \
                   frame-ancestors 'none'";

/// The URL path prefix of the page's files besides `index.html`.
pub const STATIC: &str = "/static/";

fn file(server: &ServerConfig, name: &str) -> Result<Response, ApiError> {
    let (_, content_type, embedded) = FILES
        .iter()
        .find(|(n, _, _)| *n == name)
        .ok_or_else(|| ApiError::not_found(format!("the control page has no file {name}")))?;
    let body = match &server.web_dir {
        Some(dir) => std::fs::read(dir.join(name))
            .map_err(|e| ApiError::not_found(format!("{name} in server.web_dir {}: {e}", dir.display())))?,
        None => embedded.as_bytes().to_vec(),
    };
    Ok((
        [
            (header::CONTENT_TYPE, *content_type),
            (header::CACHE_CONTROL, "no-cache"),
            (header::CONTENT_SECURITY_POLICY, CSP),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
            (header::REFERRER_POLICY, "no-referrer"),
        ],
        body,
    )
        .into_response())
}

/// `/` and `/index.html`.
pub async fn index(Extension(server): Extension<Arc<ServerConfig>>) -> Result<Response, ApiError> {
    file(&server, "index.html")
}

/// `/static/{name}`.
pub async fn asset(
    Extension(server): Extension<Arc<ServerConfig>>,
    Path(name): Path<String>,
) -> Result<Response, ApiError> {
    file(&server, &name)
}

/// Whether `path` is one of the page's files (served to anyone: the page asks for the
/// token itself).
pub fn is_page(path: &str) -> bool {
    path == "/" || path == "/index.html" || path.strip_prefix(STATIC).is_some_and(|n| FILES.iter().any(|f| f.0 == n))
}
