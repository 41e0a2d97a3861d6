//! The `gaze look` client: one blocking HTTP call to a running daemon.

use std::time::Duration;

use serde_json::Value;

/// Errors of the client.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("cannot reach the daemon at {url}: {detail} (is `gaze serve` running?)")]
    Unreachable { url: String, detail: String },
    #[error("the daemon answered {status} {code}: {message}")]
    Api { status: u16, code: String, message: String },
    #[error("the daemon sent a reply that is not what the API describes: {0}")]
    BadReply(String),
}

/// A blocking client of one daemon.
pub struct Client {
    base: String,
    token: Option<String>,
    agent: ureq::Agent,
}

impl Client {
    /// A client of the daemon at `base` (e.g. `http://127.0.0.1:8080`).
    pub fn new(base: &str, token: Option<String>, timeout: Duration) -> Client {
        let agent: ureq::Agent =
            ureq::Agent::config_builder().http_status_as_error(false).timeout_global(Some(timeout)).build().into();
        Client { base: base.trim_end_matches('/').to_string(), token, agent }
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn unreachable(&self, e: ureq::Error) -> ClientError {
        ClientError::Unreachable { url: self.base.clone(), detail: e.to_string() }
    }

    fn check(
        &self,
        mut resp: ureq::http::Response<ureq::Body>,
    ) -> Result<ureq::http::Response<ureq::Body>, ClientError> {
        let status = resp.status().as_u16();
        if status < 400 {
            return Ok(resp);
        }
        let body: Value = resp.body_mut().read_json().unwrap_or(Value::Null);
        let err = &body["error"];
        Err(ClientError::Api {
            status,
            code: err["code"].as_str().unwrap_or("unknown").to_string(),
            message: err["message"].as_str().unwrap_or("(no message)").to_string(),
        })
    }

    /// `POST /api/v1/look` and waits for the result.
    pub fn look(&self, instruction: &str) -> Result<Value, ClientError> {
        let mut req = self.agent.post(&self.url("/api/v1/look")).header("content-type", "application/json");
        if let Some(t) = &self.token {
            req = req.header("authorization", &format!("Bearer {t}"));
        }
        let resp = req
            .send_json(serde_json::json!({ "instruction": instruction, "wait": true }))
            .map_err(|e| self.unreachable(e))?;
        let mut resp = self.check(resp)?;
        let accepted = resp.status().as_u16() == 202;
        let v: Value = resp.body_mut().read_json().map_err(|e| ClientError::BadReply(e.to_string()))?;
        if accepted {
            return self.follow(&v);
        }
        Ok(v)
    }

    /// Polls a job until it ends; returns its result.
    fn follow(&self, accepted: &Value) -> Result<Value, ClientError> {
        let url =
            accepted["status_url"].as_str().ok_or_else(|| ClientError::BadReply("202 without status_url".into()))?;
        loop {
            let job = self.get_json(url)?;
            match job["status"].as_str() {
                Some("done") => return Ok(job["result"].clone()),
                Some("failed") | Some("cancelled") => {
                    return Err(ClientError::Api {
                        status: 200,
                        code: job["error"]["code"].as_str().unwrap_or("failed").into(),
                        message: job["error"]["message"].as_str().unwrap_or("the job failed").into(),
                    })
                }
                _ => std::thread::sleep(Duration::from_millis(250)),
            }
        }
    }

    fn get(&self, path: &str) -> Result<ureq::http::Response<ureq::Body>, ClientError> {
        let mut req = self.agent.get(&self.url(path));
        if let Some(t) = &self.token {
            req = req.header("authorization", &format!("Bearer {t}"));
        }
        let resp = req.call().map_err(|e| self.unreachable(e))?;
        self.check(resp)
    }

    /// GETs a JSON document.
    pub fn get_json(&self, path: &str) -> Result<Value, ClientError> {
        self.get(path)?.body_mut().read_json().map_err(|e| ClientError::BadReply(e.to_string()))
    }

    /// GETs raw bytes (a snapshot).
    pub fn get_bytes(&self, path: &str) -> Result<Vec<u8>, ClientError> {
        self.get(path)?
            .body_mut()
            .with_config()
            .limit(16 * 1024 * 1024)
            .read_to_vec()
            .map_err(|e| ClientError::BadReply(e.to_string()))
    }
}
