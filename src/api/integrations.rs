//! The webhooks' status and their dead letters (`GET /webhooks`, `POST /webhooks/{name}/retry`).

use std::sync::Arc;

use axum::extract::Path;
use axum::Extension;
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use super::error::{ApiError, ErrorBody};
use crate::integrations::webhooks::WebhooksResponse;
use crate::integrations::Integrations;

/// Every configured webhook: events pending, delivered and given up on, the last error.
#[utoipa::path(get, path = "/webhooks", tag = "integrations", responses((status = 200, body = WebhooksResponse)))]
pub async fn webhooks(Extension(ints): Extension<Arc<Integrations>>) -> Json<WebhooksResponse> {
    Json(ints.webhooks.as_ref().map(|o| o.status()).unwrap_or(WebhooksResponse { hooks: vec![] }))
}

/// `POST /webhooks/{name}/retry`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RetryResponse {
    /// Dead letters moved back to the pending queue.
    pub requeued: usize,
}

/// Puts a webhook's dead letters back in its queue, their attempts counted from 0.
#[utoipa::path(post, path = "/webhooks/{name}/retry", tag = "integrations",
    params(("name" = String, Path, description = "The webhook's name, as GET /webhooks shows it")),
    responses(
        (status = 200, body = RetryResponse),
        (status = 404, description = "No such webhook", body = ErrorBody),
    ))]
pub async fn retry(
    Extension(ints): Extension<Arc<Integrations>>,
    Path(name): Path<String>,
) -> Result<Json<RetryResponse>, ApiError> {
    let names = ints.webhooks.as_ref().map(|o| o.names()).unwrap_or_default();
    let unknown = || {
        ApiError::not_found(if names.is_empty() {
            "no webhooks are configured ([[webhooks]] in the configuration)".to_string()
        } else {
            format!(
                "no webhook named \"{}\"; the webhooks are {}",
                name.chars().take(64).collect::<String>(),
                names.join(", ")
            )
        })
    };
    let outbox = ints.webhooks.as_ref().ok_or_else(unknown)?;
    match outbox.retry(&name) {
        None => Err(unknown()),
        Some(Ok(requeued)) => Ok(Json(RetryResponse { requeued })),
        Some(Err(e)) => Err(ApiError::new(
            axum::http::StatusCode::INTERNAL_SERVER_ERROR,
            "storage_failed",
            format!("moving the dead letters back: {e}"),
        )),
    }
}
