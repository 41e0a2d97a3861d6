//! The API's one error shape, `{"error": {"code": "...", "message": "..."}}`, and the JSON
//! extractor that reports bad bodies in it (not in the framework's plain-text default).

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::de::DeserializeOwned;
use serde::Serialize;
use utoipa::ToSchema;

use crate::service::brain::BrainError;
use crate::service::ServiceError;

/// The body of every error.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

/// What went wrong, for programs (`code`) and for people (`message`).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Stable, machine-readable: `malformed_json`, `invalid_field`, `invalid_instruction`,
    /// `out_of_range`, `unknown_concept`, `not_found`, `unknown_model`, `busy`,
    /// `queue_full`, `arm_offline`, `camera_offline`, `body_too_large`, `unauthorized`,
    /// `host_not_allowed` (421), `origin_not_allowed` (403), `unsupported_media_type` (415),
    /// `too_many_clients` (429), `too_many_connections` (503), `body_timeout` (408),
    /// `bad_host` and `bad_path` (400), …
    pub code: String,
    pub message: String,
}

/// An error response.
#[derive(Debug, Clone)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: String,
    pub message: String,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &str, message: impl Into<String>) -> ApiError {
        ApiError { status, code: code.into(), message: message.into() }
    }
    pub fn not_found(message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::NOT_FOUND, "not_found", message)
    }
    pub fn invalid(code: &str, message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, code, message)
    }
}

/// Longest message sent; messages quote what the client sent (a field name, a number),
/// which can be long.
const MAX_MESSAGE_CHARS: usize = 400;

fn shorten(message: String) -> String {
    match message.char_indices().nth(MAX_MESSAGE_CHARS) {
        Some((cut, _)) => format!("{}…", &message[..cut]),
        None => message,
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if self.status.is_server_error() && self.status != StatusCode::SERVICE_UNAVAILABLE {
            tracing::error!("{} {}: {}", self.status, self.code, self.message);
        }
        let body = ErrorBody { error: ErrorDetail { code: self.code, message: shorten(self.message) } };
        (self.status, Json(body)).into_response()
    }
}

impl From<ServiceError> for ApiError {
    fn from(e: ServiceError) -> ApiError {
        let status = match &e {
            ServiceError::Invalid(_)
            | ServiceError::InvalidInstruction(_)
            | ServiceError::InvalidName(_)
            | ServiceError::InvalidField(_)
            | ServiceError::OutOfRange(_)
            | ServiceError::Limit(_)
            | ServiceError::UnknownConcept(_) => StatusCode::UNPROCESSABLE_ENTITY,
            ServiceError::NotFound(_) => StatusCode::NOT_FOUND,
            ServiceError::Busy(_) | ServiceError::Conflict(_) | ServiceError::Stopped(_) => StatusCode::CONFLICT,
            ServiceError::TooMany(_) => StatusCode::TOO_MANY_REQUESTS,
            ServiceError::Privacy(_) => StatusCode::LOCKED,
            ServiceError::QueueFull { .. } => StatusCode::TOO_MANY_REQUESTS,
            ServiceError::ArmOffline(_) | ServiceError::CameraOffline(_) | ServiceError::ShuttingDown => {
                StatusCode::SERVICE_UNAVAILABLE
            }
            ServiceError::Timeout(_) => StatusCode::GATEWAY_TIMEOUT,
            ServiceError::Brain(b) => match b {
                BrainError::UnknownModel { .. } | BrainError::UnknownTrial { .. } | BrainError::DamagedModel { .. } => {
                    StatusCode::NOT_FOUND
                }
                BrainError::NoModel
                | BrainError::NotReady(_)
                | BrainError::TrialExists(_)
                | BrainError::TrialInProgress(_)
                | BrainError::NoTrial
                | BrainError::Cancelled => StatusCode::CONFLICT,
                BrainError::Invalid(_) => StatusCode::UNPROCESSABLE_ENTITY,
                BrainError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
                _ => StatusCode::INTERNAL_SERVER_ERROR,
            },
            _ => StatusCode::INTERNAL_SERVER_ERROR,
        };
        ApiError::new(status, e.code(), e.to_string())
    }
}

/// Whether the request says its body is JSON. A body must say so: without a type, a web
/// page could send it cross-site without a preflight (an untyped blob, a beacon). The
/// request guard already refuses such bodies; this keeps the extractors safe on their own.
fn json_content_type(headers: &HeaderMap) -> Result<(), ApiError> {
    if super::guard::is_json(headers) {
        return Ok(());
    }
    let ct = headers.get(header::CONTENT_TYPE).map(|v| String::from_utf8_lossy(v.as_bytes()).to_ascii_lowercase());
    let said = match ct.as_deref().map(|c| c.split(';').next().unwrap_or("").trim()) {
        None | Some("") => "no content type".to_string(),
        Some(m) => m.chars().take(60).collect(),
    };
    Err(ApiError::new(
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "unsupported_media_type",
        format!("the body must be JSON (content-type: application/json), not {said}"),
    ))
}

/// Parses a JSON body: syntax errors are 400 `malformed_json`; anything but an object
/// (serde would take an array for a struct, field by field), wrong types, missing or unknown
/// fields are 422 `invalid_field` with serde's message (which names the fields that are
/// allowed).
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    use serde_json::error::Category;
    let malformed = |e: serde_json::Error| {
        ApiError::new(StatusCode::BAD_REQUEST, "malformed_json", format!("the body is not valid JSON: {e}"))
    };
    let first = bytes.iter().find(|b| !b.is_ascii_whitespace()).copied();
    if first != Some(b'{') {
        let v: serde_json::Value = serde_json::from_slice(bytes).map_err(malformed)?;
        let kind = match v {
            serde_json::Value::Array(_) => "an array",
            serde_json::Value::String(_) => "a string",
            serde_json::Value::Number(_) => "a number",
            serde_json::Value::Bool(_) => "a boolean",
            serde_json::Value::Null => "null",
            serde_json::Value::Object(_) => "an object",
        };
        return Err(ApiError::invalid("invalid_field", format!("the body must be a JSON object, not {kind}")));
    }
    serde_json::from_slice(bytes).map_err(|e| match e.classify() {
        Category::Syntax | Category::Eof | Category::Io => malformed(e),
        Category::Data => ApiError::invalid("invalid_field", format!("the body does not fit this endpoint: {e}")),
    })
}

async fn body_bytes<S: Send + Sync>(req: Request, state: &S) -> Result<Bytes, ApiError> {
    let typed = json_content_type(req.headers());
    let bytes = Bytes::from_request(req, state).await.map_err(|r| {
        if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "body_too_large", "the request body is over the limit")
        } else {
            ApiError::new(StatusCode::BAD_REQUEST, "bad_body", r.body_text())
        }
    })?;
    // No body needs no type (`POST /pb/reset` without one); any body must be JSON.
    if !bytes.is_empty() {
        typed?;
    }
    Ok(bytes)
}

/// A JSON body, rejected in the app's own error format.
pub struct AppJson<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for AppJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let bytes = body_bytes(req, state).await?;
        if bytes.iter().all(u8::is_ascii_whitespace) {
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                "malformed_json",
                "the body is empty; send a JSON object",
            ));
        }
        parse_json(&bytes).map(AppJson)
    }
}

/// A JSON body that may also be left out (then `T::default()`).
pub struct OptionalJson<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned + Default> FromRequest<S> for OptionalJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let bytes = body_bytes(req, state).await?;
        if bytes.iter().all(u8::is_ascii_whitespace) {
            return Ok(OptionalJson(T::default()));
        }
        parse_json(&bytes).map(OptionalJson)
    }
}
