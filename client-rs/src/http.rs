//! The HTTP back end: a blocking client of the server's `/v1` routes.
//!
//! Built on `ureq` rather than `reqwest::blocking`: ureq is synchronous
//! through and through, so a policy loop pulls in no tokio runtime and no
//! extra threads, and with default features off it compiles no TLS stack
//! (the server speaks plain HTTP on loopback or a private network).

use std::time::Duration;

use codimad_proto::{
    codec, BatchInfo, CreateBatch, Format, Observation, ResetRequest, ServerInfo, StepOutput,
    TaskInfo,
};
use ureq::http::Response;

use crate::{ClientError, ClientResult, EnvBatch};

/// Largest response body read (a batch of 1024 envs of 8 robots with every
/// view is about 300 MiB).
const MAX_RESPONSE: u64 = 1 << 30;

/// A connection to one server.
#[derive(Clone)]
pub struct HttpClient {
    agent: ureq::Agent,
    base: String,
    token: Option<String>,
}

fn transport(e: ureq::Error) -> ClientError {
    ClientError::Transport(e.to_string())
}

fn protocol(e: impl std::fmt::Display) -> ClientError {
    ClientError::Protocol(e.to_string())
}

impl HttpClient {
    /// A client of the server at `base_url`, e.g. `http://127.0.0.1:8765`.
    pub fn new(base_url: &str) -> Self {
        let config = ureq::Agent::config_builder()
            // Error answers carry a JSON body we want to read.
            .http_status_as_error(false)
            // Environment servers are local; never route them through a proxy.
            .proxy(None)
            .timeout_global(Some(Duration::from_secs(120)))
            .build();
        Self {
            agent: ureq::Agent::new_with_config(config),
            base: base_url.trim_end_matches('/').to_string(),
            token: None,
        }
    }

    /// Sends `Authorization: Bearer <token>` with every request.
    pub fn with_token(mut self, token: Option<String>) -> Self {
        self.token = token;
        self
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn auth<B>(&self, rb: ureq::RequestBuilder<B>) -> ureq::RequestBuilder<B> {
        match &self.token {
            Some(t) => rb.header("Authorization", format!("Bearer {t}")),
            None => rb,
        }
    }

    /// Reads a response, turning error answers into [`ClientError::Api`].
    fn finish(resp: Response<ureq::Body>) -> ClientResult<Vec<u8>> {
        let mut bytes = Vec::new();
        Self::finish_into(resp, &mut bytes)?;
        Ok(bytes)
    }

    /// Reads the body into `bytes` (replacing what it held), or the error
    /// the server answered. With a `Content-Length`, a buffer kept from the
    /// last step is overwritten in place: no reallocation and no zeroing of
    /// a 3 MiB observation on every step.
    fn finish_into(resp: Response<ureq::Body>, bytes: &mut Vec<u8>) -> ClientResult<()> {
        let status = resp.status().as_u16();
        let mut body = resp.into_body();
        let length = body.content_length().filter(|l| *l <= MAX_RESPONSE);
        let mut reader = body.with_config().limit(MAX_RESPONSE).reader();
        let read = match length {
            Some(len) => {
                bytes.resize(len as usize, 0);
                std::io::Read::read_exact(&mut reader, bytes)
            }
            None => {
                bytes.clear();
                std::io::Read::read_to_end(&mut reader, bytes).map(|_| ())
            }
        };
        read.map_err(|e| ClientError::Transport(e.to_string()))?;
        if status >= 400 {
            return Err(ClientError::from_error_body(Some(status), bytes));
        }
        Ok(())
    }

    fn get_json<T: serde::de::DeserializeOwned>(&self, path: &str) -> ClientResult<T> {
        let resp = self
            .auth(self.agent.get(self.url(path)))
            .call()
            .map_err(transport)?;
        serde_json::from_slice(&Self::finish(resp)?).map_err(protocol)
    }

    fn post(&self, path: &str, fmt: Format, body: &[u8]) -> ClientResult<Vec<u8>> {
        let mut out = Vec::new();
        self.post_into(path, fmt, body, &mut out)?;
        Ok(out)
    }

    /// `post`, reading the answer into `out`.
    fn post_into(
        &self,
        path: &str,
        fmt: Format,
        body: &[u8],
        out: &mut Vec<u8>,
    ) -> ClientResult<()> {
        let resp = self
            .auth(self.agent.post(self.url(path)))
            .header("Content-Type", fmt.media_type())
            .header("Accept", fmt.media_type())
            .send(body)
            .map_err(transport)?;
        Self::finish_into(resp, out)
    }

    /// `GET /v1/info`.
    pub fn info(&self) -> ClientResult<ServerInfo> {
        self.get_json("/v1/info")
    }

    /// `GET /v1/tasks`.
    pub fn tasks(&self) -> ClientResult<Vec<TaskInfo>> {
        #[derive(serde::Deserialize)]
        struct Tasks {
            tasks: Vec<TaskInfo>,
        }
        Ok(self.get_json::<Tasks>("/v1/tasks")?.tasks)
    }

    /// `GET /healthz`: whether the server answers.
    pub fn healthy(&self) -> bool {
        self.agent
            .get(self.url("/healthz"))
            .call()
            .is_ok_and(|r| r.status().is_success())
    }

    /// Creates a session; reset and step bodies then use `format`.
    pub fn create(&self, req: &CreateBatch, format: Format) -> ClientResult<HttpBatch> {
        let body = serde_json::to_vec(req).map_err(protocol)?;
        let bytes = self.post("/v1/sessions", Format::Json, &body)?;
        let info: BatchInfo = serde_json::from_slice(&bytes).map_err(protocol)?;
        Ok(HttpBatch {
            reset_path: format!("/v1/sessions/{}/reset", info.session_id),
            step_path: format!("/v1/sessions/{}/step", info.session_id),
            client: self.clone(),
            info,
            format,
            buf: Vec::new(),
            closed: false,
        })
    }
}

/// A batch held by a server session.
///
/// Dropping it closes the session (best effort); call [`HttpBatch::close`]
/// to see the answer.
pub struct HttpBatch {
    client: HttpClient,
    info: BatchInfo,
    format: Format,
    reset_path: String,
    step_path: String,
    /// The last step's answer, kept so the next is read into the same memory.
    buf: Vec<u8>,
    closed: bool,
}

impl HttpBatch {
    /// The session id.
    pub fn session_id(&self) -> &str {
        &self.info.session_id
    }

    /// The body encoding in use.
    pub fn format(&self) -> Format {
        self.format
    }

    /// `DELETE /v1/sessions/{id}`.
    pub fn close(&mut self) -> ClientResult<()> {
        self.closed = true;
        let resp = self
            .client
            .auth(
                self.client.agent.delete(
                    self.client
                        .url(&format!("/v1/sessions/{}", self.info.session_id)),
                ),
            )
            .call()
            .map_err(transport)?;
        HttpClient::finish(resp).map(|_| ())
    }
}

impl std::fmt::Debug for HttpClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The token stays out of logs.
        f.debug_struct("HttpClient")
            .field("base", &self.base)
            .field("token", &self.token.as_ref().map(|_| "***"))
            .finish()
    }
}

impl std::fmt::Debug for HttpBatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HttpBatch")
            .field("client", &self.client)
            .field("session_id", &self.info.session_id)
            .field("format", &self.format)
            .field("closed", &self.closed)
            .finish()
    }
}

impl Drop for HttpBatch {
    fn drop(&mut self) {
        if !self.closed {
            let _ = self.close();
        }
    }
}

impl EnvBatch for HttpBatch {
    fn spec(&self) -> &BatchInfo {
        &self.info
    }

    fn reset(&mut self, seeds: Option<&[u64]>, mask: Option<&[bool]>) -> ClientResult<Observation> {
        let req = ResetRequest {
            seeds: seeds.map(<[u64]>::to_vec),
            mask: mask.map(<[bool]>::to_vec),
        };
        let body = codec::encode_reset_request(self.format, &req)?;
        let bytes = self.client.post(&self.reset_path, self.format, &body)?;
        codec::decode_reset_response(self.format, &bytes).map_err(|e| protocol(e.message))
    }

    fn step(&mut self, actions: &[f32]) -> ClientResult<StepOutput> {
        let body = codec::encode_step_request(
            self.format,
            actions,
            self.info.num_envs,
            self.info.n_robots,
        )?;
        let mut bytes = std::mem::take(&mut self.buf);
        let r = self
            .client
            .post_into(&self.step_path, self.format, &body, &mut bytes)
            .and_then(|()| {
                codec::decode_step_response(self.format, &bytes).map_err(|e| protocol(e.message))
            });
        self.buf = bytes;
        r
    }
}
