//! The two body encodings of reset and step: safetensors (binary, the
//! default) and JSON (for small payloads and quick scripts).
//!
//! One encoder serves both directions of the wire so the server, the Rust
//! client and the tests read and write exactly the same bytes. The tensor
//! names, dtypes and shapes are listed in `docs/protocol.md`.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashSet};
use std::ops::DerefMut;

use codimad_sim::{AutoresetMode, EpisodeInfo, StudentBits, VecEnv, View, CELLS};
use safetensors::{Dtype, SafeTensors};
use serde::ser::{SerializeMap, Serializer};
use serde::{Deserialize, Serialize};

use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::pack;
use crate::wire::{ObsEncoding, Observation, ResetRequest, StepOutput, Tensor};

/// The canonical media type of safetensors bodies.
pub const SAFETENSORS_MEDIA_TYPE: &str = "application/octet-stream";
/// Other media types accepted as safetensors.
pub const SAFETENSORS_ALIASES: [&str; 2] = ["application/x-safetensors", "application/safetensors"];
/// The media type of JSON bodies.
pub const JSON_MEDIA_TYPE: &str = "application/json";

/// A body encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Format {
    /// safetensors (little-endian, `application/octet-stream`).
    Safetensors,
    /// JSON (`application/json`).
    Json,
}

impl Format {
    /// The encoding named by a Content-Type header; no header means safetensors.
    pub fn from_content_type(ct: Option<&str>) -> ApiResult<Format> {
        let Some(ct) = ct else {
            return Ok(Format::Safetensors);
        };
        Self::parse_media_type(ct).ok_or_else(|| {
            ApiError::new(
                ErrorCode::UnsupportedMediaType,
                format!(
                    "Content-Type `{ct}` is not supported: send {SAFETENSORS_MEDIA_TYPE} (safetensors) or {JSON_MEDIA_TYPE}"
                ),
            )
        })
    }

    /// The encoding of a response: the first JSON or safetensors type in the
    /// Accept header, else the request's encoding.
    pub fn for_response(accept: Option<&str>, request: Format) -> Format {
        accept
            .into_iter()
            .flat_map(|a| a.split(','))
            .find_map(Self::parse_media_type)
            .unwrap_or(request)
    }

    fn parse_media_type(s: &str) -> Option<Format> {
        let essence = s
            .split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase();
        if essence == JSON_MEDIA_TYPE {
            Some(Format::Json)
        } else if essence == SAFETENSORS_MEDIA_TYPE
            || SAFETENSORS_ALIASES.contains(&essence.as_str())
        {
            Some(Format::Safetensors)
        } else {
            None
        }
    }

    /// The media type to send in Content-Type.
    pub fn media_type(self) -> &'static str {
        match self {
            Format::Safetensors => SAFETENSORS_MEDIA_TYPE,
            Format::Json => JSON_MEDIA_TYPE,
        }
    }
}

// ---------------------------------------------------------------------------
// safetensors helpers

/// Where a tensor's bytes come from: borrowed `f32`s are written straight
/// into the output buffer (one pass over a 3 MiB observation, not two).
enum Src<'a> {
    F32(&'a [f32]),
    Bytes(Vec<u8>),
}

impl Src<'_> {
    fn byte_len(&self) -> usize {
        match self {
            Src::F32(x) => x.len() * 4,
            Src::Bytes(b) => b.len(),
        }
    }
}

/// One tensor of a safetensors file being written.
struct Owned<'a> {
    dtype: Dtype,
    shape: Vec<usize>,
    src: Src<'a>,
}

fn f32_tensor(shape: Vec<usize>, x: &[f32]) -> Owned<'_> {
    Owned {
        dtype: Dtype::F32,
        shape,
        src: Src::F32(x),
    }
}

fn f32_vec(x: Vec<f32>) -> Owned<'static> {
    Owned {
        dtype: Dtype::F32,
        shape: vec![x.len()],
        src: Src::Bytes(x.iter().flat_map(|v| v.to_le_bytes()).collect()),
    }
}

fn u32_tensor(x: &[u32]) -> Owned<'static> {
    Owned {
        dtype: Dtype::U32,
        shape: vec![x.len()],
        src: Src::Bytes(x.iter().flat_map(|v| v.to_le_bytes()).collect()),
    }
}

fn u64_tensor(x: &[u64]) -> Owned<'static> {
    Owned {
        dtype: Dtype::U64,
        shape: vec![x.len()],
        src: Src::Bytes(x.iter().flat_map(|v| v.to_le_bytes()).collect()),
    }
}

fn u8_tensor(x: impl ExactSizeIterator<Item = bool>) -> Owned<'static> {
    Owned {
        dtype: Dtype::U8,
        shape: vec![x.len()],
        src: Src::Bytes(x.map(u8::from).collect()),
    }
}

/// Appends `x` as little-endian bytes.
fn push_f32(out: &mut Vec<u8>, x: &[f32]) {
    if cfg!(target_endian = "little") {
        out.extend_from_slice(bytemuck::cast_slice(x));
    } else {
        out.extend(x.iter().flat_map(|v| v.to_le_bytes()));
    }
}

/// Reads little-endian `f32`s (any alignment) with one pass over the data
/// and no zeroing first (`pod_collect_to_vec` zeroes, then copies: 3 MiB
/// twice per step). Bodies are read at an aligned address in practice (the
/// header is padded to 8 bytes), which makes this one `memcpy`.
fn pull_f32(bytes: &[u8]) -> Vec<f32> {
    match bytemuck::try_cast_slice::<u8, f32>(bytes) {
        Ok(x) if cfg!(target_endian = "little") => x.to_vec(),
        _ => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
    }
}

/// An encoded body: a `Vec`, or the caller's own buffer (the zenoh adapter
/// passes shared memory, so a large answer is written once, in place).
pub enum Body<T> {
    /// Bytes on the heap.
    Vec(Vec<u8>),
    /// The buffer the caller's `alloc` gave, filled to its length.
    Buf(T),
}

impl<T: std::ops::Deref<Target = [u8]>> std::ops::Deref for Body<T> {
    type Target = [u8];

    fn deref(&self) -> &[u8] {
        match self {
            Body::Vec(v) => v,
            Body::Buf(b) => b,
        }
    }
}

impl Body<Vec<u8>> {
    /// The bytes, as a `Vec`.
    pub fn into_vec(self) -> Vec<u8> {
        match self {
            Body::Vec(v) | Body::Buf(v) => v,
        }
    }
}

/// Writes a safetensors file: an 8-byte little-endian header length, the
/// JSON header (padded with spaces to 8-byte alignment, as the reference
/// writer does), then the tensors' bytes back to back in header order.
/// Written here rather than with `safetensors::serialize` so that `f32`
/// data is copied once, straight from the batch's buffers, into a `Vec` or
/// into the buffer `alloc` gives for the body's exact length (`None`: a
/// `Vec`).
fn serialize_in<T: DerefMut<Target = [u8]>>(
    tensors: Vec<(String, Owned<'_>)>,
    alloc: impl FnOnce(usize) -> Option<T>,
) -> ApiResult<Body<T>> {
    let mut header = serde_json::Map::new();
    let mut offset = 0usize;
    for (name, t) in &tensors {
        if t.shape.iter().product::<usize>() * t.dtype.bitsize() != t.src.byte_len() * 8 {
            return Err(ApiError::new(
                ErrorCode::Internal,
                format!(
                    "tensor `{name}`: shape {:?} does not match its data",
                    t.shape
                ),
            ));
        }
        let end = offset + t.src.byte_len();
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": t.dtype, "shape": t.shape, "data_offsets": [offset, end]}),
        );
        offset = end;
    }
    let mut head = serde_json::to_vec(&header).map_err(|e| {
        ApiError::new(
            ErrorCode::Internal,
            format!("could not encode a safetensors header: {e}"),
        )
    })?;
    while head.len() % 8 != 0 {
        head.push(b' ');
    }
    let total = 8 + head.len() + offset;
    if let Some(mut buf) = alloc(total).filter(|b| b.len() == total) {
        let mut at = 0;
        let mut put = |b: &[u8]| {
            buf[at..at + b.len()].copy_from_slice(b);
            at += b.len();
        };
        put(&(head.len() as u64).to_le_bytes());
        put(&head);
        for (_, t) in &tensors {
            match &t.src {
                Src::F32(x) if cfg!(target_endian = "little") => put(bytemuck::cast_slice(x)),
                Src::F32(x) => x.iter().for_each(|v| put(&v.to_le_bytes())),
                Src::Bytes(b) => put(b),
            }
        }
        return Ok(Body::Buf(buf));
    }
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(&(head.len() as u64).to_le_bytes());
    out.extend_from_slice(&head);
    for (_, t) in &tensors {
        match &t.src {
            Src::F32(x) => push_f32(&mut out, x),
            Src::Bytes(b) => out.extend_from_slice(b),
        }
    }
    Ok(Body::Vec(out))
}

/// The `alloc` of a body that goes in a `Vec` (a transport with no buffers
/// of its own).
pub fn no_buffer(_: usize) -> Option<Vec<u8>> {
    None
}

/// [`serialize_in`] into a `Vec`.
fn serialize(tensors: Vec<(String, Owned<'_>)>) -> ApiResult<Vec<u8>> {
    serialize_in(tensors, no_buffer).map(Body::into_vec)
}

fn parse_safetensors(body: &[u8]) -> ApiResult<SafeTensors<'_>> {
    SafeTensors::deserialize(body)
        .map_err(|e| ApiError::bad_request(format!("body is not valid safetensors: {e}")))
}

fn check_names(st: &SafeTensors<'_>, allowed: &dyn Fn(&str) -> bool) -> ApiResult<()> {
    for name in st.names() {
        if !allowed(name) {
            return Err(ApiError::bad_request(format!(
                "unexpected tensor `{name}` in the body"
            )));
        }
    }
    Ok(())
}

fn dtype_name(d: Dtype) -> String {
    format!("{d:?}")
}

fn read_f32(st: &SafeTensors<'_>, name: &str) -> ApiResult<Option<(Vec<usize>, Vec<f32>)>> {
    let Ok(t) = st.tensor(name) else {
        return Ok(None);
    };
    if t.dtype() != Dtype::F32 {
        return Err(ApiError::new(
            ErrorCode::WrongDtype,
            format!("`{name}` must be F32, got {}", dtype_name(t.dtype())),
        ));
    }
    let data = pull_f32(t.data());
    Ok(Some((t.shape().to_vec(), data)))
}

fn one_d(name: &str, shape: &[usize]) -> ApiResult<()> {
    if shape.len() != 1 {
        return Err(ApiError::new(
            ErrorCode::ShapeMismatch,
            format!("`{name}` must be one-dimensional [M], got shape {shape:?}"),
        ));
    }
    Ok(())
}

fn read_u64(st: &SafeTensors<'_>, name: &str) -> ApiResult<Option<Vec<u64>>> {
    let Ok(t) = st.tensor(name) else {
        return Ok(None);
    };
    if t.dtype() != Dtype::U64 {
        return Err(ApiError::new(
            ErrorCode::WrongDtype,
            format!("`{name}` must be U64, got {}", dtype_name(t.dtype())),
        ));
    }
    one_d(name, t.shape())?;
    Ok(Some(
        t.data()
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect(),
    ))
}

fn read_u32(st: &SafeTensors<'_>, name: &str) -> ApiResult<Option<Vec<u32>>> {
    let Ok(t) = st.tensor(name) else {
        return Ok(None);
    };
    if t.dtype() != Dtype::U32 {
        return Err(ApiError::new(
            ErrorCode::WrongDtype,
            format!("`{name}` must be U32, got {}", dtype_name(t.dtype())),
        ));
    }
    one_d(name, t.shape())?;
    Ok(Some(
        t.data()
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
    ))
}

/// Flags travel as U8 (0 or 1); BOOL is accepted too.
fn read_flags(st: &SafeTensors<'_>, name: &str) -> ApiResult<Option<Vec<bool>>> {
    let Ok(t) = st.tensor(name) else {
        return Ok(None);
    };
    if t.dtype() != Dtype::U8 && t.dtype() != Dtype::BOOL {
        return Err(ApiError::new(
            ErrorCode::WrongDtype,
            format!(
                "`{name}` must be U8 (or BOOL), got {}",
                dtype_name(t.dtype())
            ),
        ));
    }
    one_d(name, t.shape())?;
    // A flag is 0 or 1: a U8 is the dtype of a bool here, not a count.
    if let Some((i, b)) = t.data().iter().enumerate().find(|(_, &b)| b > 1) {
        return Err(ApiError::new(
            ErrorCode::WrongDtype,
            format!("`{name}` holds flags (0 or 1), got {b} at index {i}"),
        ));
    }
    Ok(Some(t.data().iter().map(|b| *b != 0).collect()))
}

fn require<T>(v: Option<T>, name: &str) -> ApiResult<T> {
    v.ok_or_else(|| ApiError::bad_request(format!("missing tensor `{name}`")))
}

fn parse_json<'a, T: Deserialize<'a>>(body: &'a [u8], what: &str) -> ApiResult<T> {
    serde_json::from_slice(body)
        .map_err(|e| ApiError::bad_request(format!("malformed {what}: {e}")))
}

// ---------------------------------------------------------------------------
// Requests: reset and step

/// The step request in JSON: `{"actions": [[[vx, vy], ...], ...]}` ([M, N, 2],
/// or flat with M*N*2 numbers). `null` stands for a non-finite value.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StepJsonRequest {
    actions: serde_json::Value,
}

/// Flattens a rectangular nested JSON array of numbers (or `null`, read as
/// NaN so that it is refused as a non-finite action).
fn flatten_json(v: &serde_json::Value, out: &mut Vec<f32>) -> Result<Vec<usize>, String> {
    match v {
        serde_json::Value::Number(x) => {
            let f = x.as_f64().ok_or("not a number")?;
            out.push(f as f32);
            Ok(vec![])
        }
        serde_json::Value::Null => {
            out.push(f32::NAN);
            Ok(vec![])
        }
        serde_json::Value::Array(items) => {
            let mut inner: Option<Vec<usize>> = None;
            for it in items {
                let s = flatten_json(it, out)?;
                match &inner {
                    None => inner = Some(s),
                    Some(prev) if *prev != s => return Err("ragged array".into()),
                    _ => {}
                }
            }
            let mut shape = vec![items.len()];
            shape.extend(inner.unwrap_or_default());
            Ok(shape)
        }
        other => Err(format!("expected numbers, found {other}")),
    }
}

/// Decodes a step request to `[M, N, 2]` f32 actions. The shape is checked
/// here; finiteness is the simulation's check.
pub fn decode_step_request(fmt: Format, body: &[u8], m: usize, n: usize) -> ApiResult<Vec<f32>> {
    let expected = [m, n, 2];
    let (shape, data) = match fmt {
        Format::Safetensors => {
            let st = parse_safetensors(body)?;
            check_names(&st, &|s| s == "actions")?;
            require(read_f32(&st, "actions")?, "actions")?
        }
        Format::Json => {
            let req: StepJsonRequest = parse_json(body, "step request")?;
            let mut data = Vec::with_capacity(m * n * 2);
            let shape = flatten_json(&req.actions, &mut data)
                .map_err(|e| ApiError::bad_request(format!("`actions`: {e}")))?;
            if shape.len() == 1 && shape[0] == m * n * 2 {
                (expected.to_vec(), data)
            } else {
                (shape, data)
            }
        }
    };
    if shape != expected {
        return Err(ApiError::new(
            ErrorCode::ShapeMismatch,
            format!("`actions` must have shape {expected:?} (M, N, 2), got {shape:?}"),
        ));
    }
    Ok(data)
}

/// Encodes a step request (client side). `actions` is `[M, N, 2]`.
pub fn encode_step_request(fmt: Format, actions: &[f32], m: usize, n: usize) -> ApiResult<Vec<u8>> {
    match fmt {
        Format::Safetensors => {
            // A wrong length goes out flat so the server names the mismatch.
            let shape = if actions.len() == m * n * 2 {
                vec![m, n, 2]
            } else {
                vec![actions.len()]
            };
            serialize(vec![("actions".to_string(), f32_tensor(shape, actions))])
        }
        // Flat is valid and avoids building nested vectors.
        Format::Json => json_bytes(&serde_json::json!({ "actions": actions })),
    }
}

/// Decodes a reset request; an empty body means "reset all, own seeds".
pub fn decode_reset_request(fmt: Format, body: &[u8]) -> ApiResult<ResetRequest> {
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(ResetRequest::default());
    }
    match fmt {
        Format::Safetensors => {
            let st = parse_safetensors(body)?;
            check_names(&st, &|s| s == "seeds" || s == "mask")?;
            Ok(ResetRequest {
                seeds: read_u64(&st, "seeds")?,
                mask: read_flags(&st, "mask")?,
            })
        }
        Format::Json => parse_json(body, "reset request"),
    }
}

/// Encodes a reset request (client side).
pub fn encode_reset_request(fmt: Format, req: &ResetRequest) -> ApiResult<Vec<u8>> {
    match fmt {
        Format::Safetensors => {
            let mut t = Vec::new();
            if let Some(s) = &req.seeds {
                t.push(("seeds".to_string(), u64_tensor(s)));
            }
            if let Some(k) = &req.mask {
                t.push(("mask".to_string(), u8_tensor(k.iter().copied())));
            }
            if t.is_empty() {
                return Ok(Vec::new());
            }
            serialize(t)
        }
        Format::Json => json_bytes(req),
    }
}

fn json_bytes<T: Serialize + ?Sized>(v: &T) -> ApiResult<Vec<u8>> {
    serde_json::to_vec(v)
        .map_err(|e| ApiError::new(ErrorCode::Internal, format!("could not encode JSON: {e}")))
}

// ---------------------------------------------------------------------------
// Responses: reset and step

/// One view's array: name, shape, cells.
type ObsItem<'a> = (View, Vec<usize>, Cells<'a>);

/// A view's cells: `f32` (borrowed from a batch or owned), or the student
/// view of a batch that holds it in bits, for the `packed` encoding, with
/// the envs whose rows are sent (final observations: the others are zero).
enum Cells<'a> {
    F32(Cow<'a, [f32]>),
    Bits {
        bits: &'a [StudentBits],
        n: usize,
        rows: Option<Vec<bool>>,
    },
}

impl Cells<'_> {
    /// The `f32` cells (decoded from bits, unsent rows zero).
    fn f32(&self) -> Cow<'_, [f32]> {
        match self {
            Cells::F32(d) => Cow::Borrowed(d.as_ref()),
            Cells::Bits { bits, n, rows } => {
                let mut d = codimad_sim::bits::decode_student(bits);
                if let Some(rows) = rows {
                    zero_rows(&mut d, 4 * CELLS * n, rows);
                }
                Cow::Owned(d)
            }
        }
    }
}

/// A borrowed view of a step's results, from a live `VecEnv` or a
/// [`StepOutput`], so one encoder serves both.
struct OutRef<'a> {
    obs: Vec<ObsItem<'a>>,
    reward: &'a [f32],
    terminated: &'a [bool],
    truncated: &'a [bool],
    collisions: &'a [u32],
    final_info: &'a [Option<EpisodeInfo>],
    final_obs: Vec<ObsItem<'a>>,
}

fn shape_of(env: &VecEnv, view: View) -> Vec<usize> {
    let m = env.num_envs();
    match view {
        View::State => vec![m, env.state_dim()],
        v => vec![
            m,
            env.config().env.common.n_robots,
            v.channels(),
            codimad_sim::GRID,
            codimad_sim::GRID,
        ],
    }
}

/// The observations of a batch; with `bits`, a student view held in bits
/// stays in bits (for the `packed` encoding).
fn env_obs(env: &VecEnv, bits: bool) -> Vec<ObsItem<'_>> {
    let b = env.buffers();
    let n = env.n_robots();
    env.config()
        .views
        .iter()
        .map(|v| {
            let cells = match b.student_bits() {
                Some(sb) if bits && v == View::Student => Cells::Bits {
                    bits: sb,
                    n,
                    rows: None,
                },
                _ => Cells::F32(Cow::Borrowed(b.view(v))),
            };
            (v, shape_of(env, v), cells)
        })
        .collect()
}

/// Zeroes the rows (of `per` cells, one per env) not marked in `keep`.
fn zero_rows(data: &mut [f32], per: usize, keep: &[bool]) {
    for (row, k) in data.chunks_mut(per.max(1)).zip(keep) {
        if !k {
            row.fill(0.0);
        }
    }
}

/// `same_step` final observations, with rows of envs that did not end zeroed
/// so that no stale data goes out and every transport sends the same bits.
fn env_final_obs(env: &VecEnv, bits: bool) -> Vec<ObsItem<'_>> {
    let ended: Vec<bool> = env.final_info().iter().map(Option::is_some).collect();
    if env.config().autoreset != AutoresetMode::SameStep || !ended.contains(&true) {
        return Vec::new();
    }
    let m = env.num_envs();
    let fin = env.final_obs();
    env.config()
        .views
        .iter()
        .map(|v| {
            if let (Some(sb), true, View::Student) = (fin.student_bits(), bits, v) {
                let cells = Cells::Bits {
                    bits: sb,
                    n: env.n_robots(),
                    rows: Some(ended.clone()),
                };
                return (v, shape_of(env, v), cells);
            }
            let src = fin.view(v);
            let mut data = src.to_vec();
            zero_rows(&mut data, src.len() / m.max(1), &ended);
            (v, shape_of(env, v), Cells::F32(Cow::Owned(data)))
        })
        .collect()
}

fn env_out(env: &VecEnv, bits: bool) -> OutRef<'_> {
    let b = env.buffers();
    OutRef {
        obs: env_obs(env, bits),
        reward: &b.reward,
        terminated: &b.terminated,
        truncated: &b.truncated,
        collisions: &b.collisions,
        final_info: env.final_info(),
        final_obs: env_final_obs(env, bits),
    }
}

fn obs_ref(o: &Observation) -> Vec<ObsItem<'_>> {
    o.views
        .iter()
        .map(|(v, t)| {
            let cells = Cells::F32(Cow::Borrowed(t.data.as_slice()));
            (*v, t.shape.clone(), cells)
        })
        .collect()
}

fn obs_owned(o: Vec<ObsItem<'_>>) -> Observation {
    Observation {
        views: o
            .into_iter()
            .map(|(v, shape, d)| {
                (
                    v,
                    Tensor {
                        shape,
                        data: match d {
                            Cells::F32(d) => d.into_owned(),
                            bits => bits.f32().into_owned(),
                        },
                    },
                )
            })
            .collect(),
    }
}

/// With `packed`, the renderer's velocity parameters ([`pack::velocity_hints`]).
fn velocity_hints(env: &VecEnv, enc: ObsEncoding) -> Option<Vec<[f32; 2]>> {
    (enc == ObsEncoding::Packed).then(|| pack::velocity_hints(env))
}

/// Whether a response in `fmt` and `enc` takes a student view held in bits
/// as bits (packed safetensors; JSON carries `f32`).
fn wants_bits(fmt: Format, enc: ObsEncoding) -> bool {
    fmt == Format::Safetensors && enc == ObsEncoding::Packed
}

/// The observations of a batch, owned (what a reset returns in-process).
pub fn observation(env: &VecEnv) -> Observation {
    obs_owned(env_obs(env, false))
}

/// The results of the last step of a batch, owned (what a step returns
/// in-process); identical to what the wire carries.
pub fn step_output(env: &VecEnv) -> StepOutput {
    let r = env_out(env, false);
    StepOutput {
        obs: obs_owned(r.obs),
        reward: r.reward.to_vec(),
        terminated: r.terminated.to_vec(),
        truncated: r.truncated.to_vec(),
        collisions: r.collisions.to_vec(),
        final_info: r.final_info.to_vec(),
        final_obs: obs_owned(r.final_obs),
    }
}

/// Encodes the observations of a batch (the reset response).
pub fn encode_reset_response(env: &VecEnv, fmt: Format, enc: ObsEncoding) -> ApiResult<Vec<u8>> {
    let hints = velocity_hints(env, enc);
    let obs = env_obs(env, wants_bits(fmt, enc));
    encode_obs_only_in(&obs, fmt, enc, hints.as_deref(), no_buffer).map(Body::into_vec)
}

/// [`encode_reset_response`], safetensors bodies written into the buffer
/// `alloc` gives for the body's length when it gives one.
pub fn encode_reset_response_in<T: DerefMut<Target = [u8]>>(
    env: &VecEnv,
    fmt: Format,
    enc: ObsEncoding,
    alloc: impl FnOnce(usize) -> Option<T>,
) -> ApiResult<Body<T>> {
    let hints = velocity_hints(env, enc);
    let obs = env_obs(env, wants_bits(fmt, enc));
    encode_obs_only_in(&obs, fmt, enc, hints.as_deref(), alloc)
}

/// Encodes an owned observation (the reset response).
pub fn encode_observation(o: &Observation, fmt: Format, enc: ObsEncoding) -> ApiResult<Vec<u8>> {
    encode_obs_only_in(&obs_ref(o), fmt, enc, None, no_buffer).map(Body::into_vec)
}

/// Encodes the last step of a batch (the step response).
pub fn encode_step_response(env: &VecEnv, fmt: Format, enc: ObsEncoding) -> ApiResult<Vec<u8>> {
    let hints = velocity_hints(env, enc);
    let out = env_out(env, wants_bits(fmt, enc));
    encode_out_in(&out, fmt, enc, hints.as_deref(), no_buffer).map(Body::into_vec)
}

/// [`encode_step_response`], safetensors bodies written into the buffer
/// `alloc` gives for the body's length when it gives one.
pub fn encode_step_response_in<T: DerefMut<Target = [u8]>>(
    env: &VecEnv,
    fmt: Format,
    enc: ObsEncoding,
    alloc: impl FnOnce(usize) -> Option<T>,
) -> ApiResult<Body<T>> {
    let hints = velocity_hints(env, enc);
    let out = env_out(env, wants_bits(fmt, enc));
    encode_out_in(&out, fmt, enc, hints.as_deref(), alloc)
}

/// Encodes an owned step output (the step response).
pub fn encode_step_output(o: &StepOutput, fmt: Format, enc: ObsEncoding) -> ApiResult<Vec<u8>> {
    encode_out_in(
        &OutRef {
            obs: obs_ref(&o.obs),
            reward: &o.reward,
            terminated: &o.terminated,
            truncated: &o.truncated,
            collisions: &o.collisions,
            final_info: &o.final_info,
            final_obs: obs_ref(&o.final_obs),
        },
        fmt,
        enc,
        None,
        no_buffer,
    )
    .map(Body::into_vec)
}

/// `{"student": {"shape": [...], "data": [...]}, ...}`
struct ObsJson<'a, 'b>(&'b [ObsItem<'a>]);

impl Serialize for ObsJson<'_, '_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        #[derive(Serialize)]
        struct T<'c> {
            shape: &'c [usize],
            data: &'c [f32],
        }
        let mut map = s.serialize_map(Some(self.0.len()))?;
        for (v, shape, cells) in self.0 {
            let data = &cells.f32();
            map.serialize_entry(v.name(), &T { shape, data })?;
        }
        map.end()
    }
}

fn encode_obs_only_in<T: DerefMut<Target = [u8]>>(
    obs: &[ObsItem<'_>],
    fmt: Format,
    enc: ObsEncoding,
    hints: Option<&[[f32; 2]]>,
    alloc: impl FnOnce(usize) -> Option<T>,
) -> ApiResult<Body<T>> {
    match fmt {
        Format::Json => {
            #[derive(Serialize)]
            struct R<'a, 'b> {
                obs: ObsJson<'a, 'b>,
            }
            json_bytes(&R { obs: ObsJson(obs) }).map(Body::Vec)
        }
        Format::Safetensors => serialize_in(obs_tensors(obs, enc, hints), alloc),
    }
}

fn obs_tensors<'a>(
    obs: &'a [ObsItem<'_>],
    enc: ObsEncoding,
    hints: Option<&[[f32; 2]]>,
) -> Vec<(String, Owned<'a>)> {
    let mut t = Vec::with_capacity(2 * obs.len());
    push_views(&mut t, "", obs, enc, hints);
    t
}

/// The tensors of some views: `{prefix}{view}` in `f32`, or (`packed`, grid
/// views) `{prefix}{view}.codes` and `{prefix}{view}.packed`.
fn push_views<'a>(
    t: &mut Vec<(String, Owned<'a>)>,
    prefix: &str,
    obs: &'a [ObsItem<'_>],
    enc: ObsEncoding,
    hints: Option<&[[f32; 2]]>,
) {
    for (v, shape, cells) in obs {
        let g = codimad_sim::GRID;
        let grid = shape.len() == 5 && shape[3] == g && shape[4] == g;
        let name = format!("{prefix}{}", v.name());
        let d = match cells {
            Cells::Bits { bits, n, rows } if enc == ObsEncoding::Packed && grid => {
                let (codes, bytes) = pack::pack_student_bits(bits, *n, rows.as_deref());
                push_packed(t, &name, shape, codes, bytes);
                continue;
            }
            Cells::Bits { .. } => {
                let d = cells.f32();
                let bytes = d.iter().flat_map(|x| x.to_le_bytes()).collect();
                t.push((
                    name,
                    Owned {
                        dtype: Dtype::F32,
                        shape: shape.clone(),
                        src: Src::Bytes(bytes),
                    },
                ));
                continue;
            }
            Cells::F32(d) => d.as_ref(),
        };
        if enc == ObsEncoding::Packed && *v != View::State && grid && d.len() % (g * g) == 0 {
            let (codes, bytes) = pack::pack(d, shape[2], hints);
            push_packed(t, &name, shape, codes, bytes);
        } else {
            t.push((name, f32_tensor(shape.clone(), d)));
        }
    }
}

/// A packed grid view's two tensors, `{name}.codes` and `{name}.packed`.
fn push_packed(
    t: &mut Vec<(String, Owned<'_>)>,
    name: &str,
    shape: &[usize],
    codes: Vec<u8>,
    bytes: Vec<u8>,
) {
    let n = bytes.len();
    t.push((
        format!("{name}{CODES_SUFFIX}"),
        Owned {
            dtype: Dtype::U8,
            shape: shape[..3].to_vec(),
            src: Src::Bytes(codes),
        },
    ));
    t.push((
        format!("{name}{PACKED_SUFFIX}"),
        Owned {
            dtype: Dtype::U8,
            shape: vec![n],
            src: Src::Bytes(bytes),
        },
    ));
}

fn encode_out_in<T: DerefMut<Target = [u8]>>(
    r: &OutRef<'_>,
    fmt: Format,
    enc: ObsEncoding,
    hints: Option<&[[f32; 2]]>,
    alloc: impl FnOnce(usize) -> Option<T>,
) -> ApiResult<Body<T>> {
    match fmt {
        Format::Json => {
            #[derive(Serialize)]
            struct R<'a, 'b> {
                obs: ObsJson<'a, 'b>,
                reward: &'b [f32],
                terminated: &'b [bool],
                truncated: &'b [bool],
                collisions: &'b [u32],
                final_info: &'b [Option<EpisodeInfo>],
                final_obs: ObsJson<'a, 'b>,
            }
            json_bytes(&R {
                obs: ObsJson(&r.obs),
                reward: r.reward,
                terminated: r.terminated,
                truncated: r.truncated,
                collisions: r.collisions,
                final_info: r.final_info,
                final_obs: ObsJson(&r.final_obs),
            })
            .map(Body::Vec)
        }
        Format::Safetensors => serialize_in(out_tensors(r, enc, hints), alloc),
    }
}

fn out_tensors<'a>(
    r: &'a OutRef<'_>,
    enc: ObsEncoding,
    hints: Option<&[[f32; 2]]>,
) -> Vec<(String, Owned<'a>)> {
    let m = r.reward.len();
    let mut t: Vec<(String, Owned<'_>)> = Vec::with_capacity(24);
    push_views(&mut t, "", &r.obs, enc, hints);
    t.push(("reward".into(), f32_tensor(vec![m], r.reward)));
    t.push(("terminated".into(), u8_tensor(r.terminated.iter().copied())));
    t.push(("truncated".into(), u8_tensor(r.truncated.iter().copied())));
    t.push(("collisions".into(), u32_tensor(r.collisions)));
    let fi = r.final_info;
    let get = |f: &dyn Fn(&EpisodeInfo) -> f32| -> Vec<f32> {
        fi.iter().map(|i| i.as_ref().map_or(0.0, f)).collect()
    };
    let get_u = |f: &dyn Fn(&EpisodeInfo) -> u32| -> Vec<u32> {
        fi.iter().map(|i| i.as_ref().map_or(0, f)).collect()
    };
    let get_b = |f: fn(&EpisodeInfo) -> bool| fi.iter().map(move |i| i.as_ref().is_some_and(f));
    t.push((
        "final_mask".into(),
        u8_tensor(fi.iter().map(Option::is_some)),
    ));
    t.push(("final_metric".into(), f32_vec(get(&|i| i.metric))));
    t.push(("final_success".into(), u8_tensor(get_b(|i| i.success))));
    t.push((
        "final_collisions".into(),
        u32_tensor(&get_u(&|i| i.collisions)),
    ));
    t.push(("final_length".into(), u32_tensor(&get_u(&|i| i.length))));
    t.push(("final_return".into(), f32_vec(get(&|i| i.episode_return))));
    t.push((
        "final_terminated".into(),
        u8_tensor(get_b(|i| i.terminated)),
    ));
    // The final states are gone (reset): no hints for their planes.
    push_views(&mut t, "final_", &r.final_obs, enc, None);
    t
}

#[derive(Deserialize)]
struct TensorJson {
    shape: Vec<usize>,
    data: Vec<f32>,
}

fn obs_from_json(map: BTreeMap<String, TensorJson>) -> ApiResult<Observation> {
    let mut views = Vec::new();
    for (name, t) in map {
        let v: View = name
            .parse()
            .map_err(|e: codimad_sim::SimError| ApiError::bad_request(e.to_string()))?;
        if t.shape.iter().product::<usize>() != t.data.len() {
            return Err(ApiError::new(
                ErrorCode::ShapeMismatch,
                format!(
                    "`{name}`: shape {:?} does not match {} values",
                    t.shape,
                    t.data.len()
                ),
            ));
        }
        views.push((
            v,
            Tensor {
                shape: t.shape,
                data: t.data,
            },
        ));
    }
    views.sort_by_key(|(v, _)| View::ALL.iter().position(|w| w == v));
    Ok(Observation { views })
}

fn obs_from_safetensors(st: &SafeTensors<'_>, prefix: &str) -> ApiResult<Observation> {
    let mut views = Vec::new();
    for v in View::ALL {
        let name = format!("{prefix}{}", v.name());
        if let Some((shape, data)) = read_f32(st, &name)? {
            views.push((v, Tensor { shape, data }));
        } else if let Some(t) = read_packed(st, &name, v)? {
            views.push((v, t));
        }
    }
    Ok(Observation { views })
}

/// Suffix of a packed view's plane codes.
pub const CODES_SUFFIX: &str = ".codes";
/// Suffix of a packed view's plane bytes.
pub const PACKED_SUFFIX: &str = ".packed";

fn u8_data<'a>(st: &'a SafeTensors<'_>, name: &str) -> ApiResult<Option<(Vec<usize>, &'a [u8])>> {
    let Ok(t) = st.tensor(name) else {
        return Ok(None);
    };
    if t.dtype() != Dtype::U8 {
        return Err(ApiError::new(
            ErrorCode::WrongDtype,
            format!("`{name}` must be U8, got {}", dtype_name(t.dtype())),
        ));
    }
    Ok(Some((t.shape().to_vec(), t.data())))
}

/// A packed grid view `name` (its `.codes` and `.packed` tensors), decoded
/// to `f32` `[M, N, C, 32, 32]`.
fn read_packed(st: &SafeTensors<'_>, name: &str, v: View) -> ApiResult<Option<Tensor>> {
    let codes_name = format!("{name}{CODES_SUFFIX}");
    let packed_name = format!("{name}{PACKED_SUFFIX}");
    let Some((shape, codes)) = u8_data(st, &codes_name)? else {
        if st.tensor(&packed_name).is_ok() {
            return Err(ApiError::bad_request(format!(
                "`{packed_name}` came without `{codes_name}`"
            )));
        }
        return Ok(None);
    };
    let (_, bytes) = require(u8_data(st, &packed_name)?, &packed_name)?;
    if shape.len() != 3 || shape[2] != v.channels() {
        return Err(ApiError::new(
            ErrorCode::ShapeMismatch,
            format!(
                "`{codes_name}` must be [M, N, {}], got {shape:?}",
                v.channels()
            ),
        ));
    }
    let data = pack::unpack(codes, bytes)
        .map_err(|e| ApiError::new(e.code, format!("`{packed_name}`: {}", e.message)))?;
    let g = codimad_sim::GRID;
    Ok(Some(Tensor {
        shape: vec![shape[0], shape[1], shape[2], g, g],
        data,
    }))
}

const STEP_TENSORS: [&str; 11] = [
    "reward",
    "terminated",
    "truncated",
    "collisions",
    "final_mask",
    "final_metric",
    "final_success",
    "final_collisions",
    "final_length",
    "final_return",
    "final_terminated",
];

fn is_view_name(s: &str) -> bool {
    View::ALL.iter().any(|v| v.name() == s)
        || [CODES_SUFFIX, PACKED_SUFFIX].iter().any(|suffix| {
            s.strip_suffix(suffix)
                .is_some_and(|g| View::ALL.iter().any(|v| *v != View::State && v.name() == g))
        })
}

/// Decodes a reset response (client side).
pub fn decode_reset_response(fmt: Format, body: &[u8]) -> ApiResult<Observation> {
    match fmt {
        Format::Json => {
            #[derive(Deserialize)]
            struct R {
                obs: BTreeMap<String, TensorJson>,
            }
            obs_from_json(parse_json::<R>(body, "reset response")?.obs)
        }
        Format::Safetensors => {
            let st = parse_safetensors(body)?;
            check_names(&st, &is_view_name)?;
            obs_from_safetensors(&st, "")
        }
    }
}

/// Decodes a step response (client side).
pub fn decode_step_response(fmt: Format, body: &[u8]) -> ApiResult<StepOutput> {
    let out = match fmt {
        Format::Json => {
            #[derive(Deserialize)]
            struct R {
                obs: BTreeMap<String, TensorJson>,
                reward: Vec<f32>,
                terminated: Vec<bool>,
                truncated: Vec<bool>,
                collisions: Vec<u32>,
                final_info: Vec<Option<EpisodeInfo>>,
                #[serde(default)]
                final_obs: BTreeMap<String, TensorJson>,
            }
            let r: R = parse_json(body, "step response")?;
            StepOutput {
                obs: obs_from_json(r.obs)?,
                reward: r.reward,
                terminated: r.terminated,
                truncated: r.truncated,
                collisions: r.collisions,
                final_info: r.final_info,
                final_obs: obs_from_json(r.final_obs)?,
            }
        }
        Format::Safetensors => {
            let st = parse_safetensors(body)?;
            let known: HashSet<&str> = STEP_TENSORS.into_iter().collect();
            check_names(&st, &|s| {
                known.contains(s)
                    || is_view_name(s)
                    || s.strip_prefix("final_").is_some_and(is_view_name)
            })?;
            let (rshape, reward) = require(read_f32(&st, "reward")?, "reward")?;
            one_d("reward", &rshape)?;
            let m = reward.len();
            let mask = require(read_flags(&st, "final_mask")?, "final_mask")?;
            let metric = require(read_f32(&st, "final_metric")?, "final_metric")?.1;
            let success = require(read_flags(&st, "final_success")?, "final_success")?;
            let coll = require(read_u32(&st, "final_collisions")?, "final_collisions")?;
            let length = require(read_u32(&st, "final_length")?, "final_length")?;
            let ret = require(read_f32(&st, "final_return")?, "final_return")?.1;
            let term = require(read_flags(&st, "final_terminated")?, "final_terminated")?;
            let lens = [
                mask.len(),
                metric.len(),
                success.len(),
                coll.len(),
                length.len(),
                ret.len(),
                term.len(),
            ];
            if lens.iter().any(|l| *l != m) {
                return Err(ApiError::new(
                    ErrorCode::ShapeMismatch,
                    format!("final_* tensors must all have length {m}, got {lens:?}"),
                ));
            }
            let final_info = (0..m)
                .map(|i| {
                    mask[i].then(|| EpisodeInfo {
                        metric: metric[i],
                        success: success[i],
                        collisions: coll[i],
                        length: length[i],
                        episode_return: ret[i],
                        terminated: term[i],
                    })
                })
                .collect();
            StepOutput {
                obs: obs_from_safetensors(&st, "")?,
                reward,
                terminated: require(read_flags(&st, "terminated")?, "terminated")?,
                truncated: require(read_flags(&st, "truncated")?, "truncated")?,
                collisions: require(read_u32(&st, "collisions")?, "collisions")?,
                final_info,
                final_obs: obs_from_safetensors(&st, "final_")?,
            }
        }
    };
    let m = out.reward.len();
    if out.terminated.len() != m
        || out.truncated.len() != m
        || out.collisions.len() != m
        || out.final_info.len() != m
    {
        return Err(ApiError::new(
            ErrorCode::ShapeMismatch,
            format!(
                "reward, terminated, truncated, collisions and final_info must all have length {m}"
            ),
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn content_types() {
        assert_eq!(
            Format::from_content_type(None).unwrap(),
            Format::Safetensors
        );
        assert_eq!(
            Format::from_content_type(Some("application/json; charset=utf-8")).unwrap(),
            Format::Json
        );
        assert_eq!(
            Format::from_content_type(Some("application/x-safetensors")).unwrap(),
            Format::Safetensors
        );
        let e = Format::from_content_type(Some("text/plain")).unwrap_err();
        assert_eq!(e.code, ErrorCode::UnsupportedMediaType);
        assert_eq!(
            Format::for_response(Some("text/html, application/json"), Format::Safetensors),
            Format::Json
        );
        assert_eq!(
            Format::for_response(Some("*/*"), Format::Json),
            Format::Json
        );
    }

    #[test]
    fn a_reset_mask_holds_flags_only() {
        let body = |vals: Vec<u8>| {
            serialize(vec![(
                "mask".to_string(),
                Owned {
                    dtype: Dtype::U8,
                    shape: vec![vals.len()],
                    src: Src::Bytes(vals),
                },
            )])
            .unwrap()
        };
        let ok = decode_reset_request(Format::Safetensors, &body(vec![0, 1, 1])).unwrap();
        assert_eq!(ok.mask, Some(vec![false, true, true]));
        let e = decode_reset_request(Format::Safetensors, &body(vec![0, 2, 1])).unwrap_err();
        assert_eq!(e.code, ErrorCode::WrongDtype);
        assert!(e.message.contains("got 2 at index 1"), "{e}");
    }

    #[test]
    fn step_request_round_trips_in_both_formats() {
        let a: Vec<f32> = (0..12).map(|i| i as f32 * 0.1 - 0.3).collect();
        for fmt in [Format::Safetensors, Format::Json] {
            let b = encode_step_request(fmt, &a, 2, 3).unwrap();
            assert_eq!(decode_step_request(fmt, &b, 2, 3).unwrap(), a);
            let e = decode_step_request(fmt, &b, 3, 3).unwrap_err();
            assert_eq!(e.code, ErrorCode::ShapeMismatch, "{e}");
        }
    }

    #[test]
    fn nested_json_actions_and_nulls() {
        let b = br#"{"actions": [[[1, 2], [3, null]]]}"#;
        let a = decode_step_request(Format::Json, b, 1, 2).unwrap();
        assert_eq!(&a[..3], &[1.0, 2.0, 3.0]);
        assert!(a[3].is_nan());
        let e =
            decode_step_request(Format::Json, br#"{"actions": [[1, 2], [3]]}"#, 1, 2).unwrap_err();
        assert_eq!(e.code, ErrorCode::BadRequest);
    }

    #[test]
    fn wrong_dtype_is_reported() {
        let t = Owned {
            dtype: Dtype::F64,
            shape: vec![1, 1, 2],
            src: Src::Bytes(vec![0; 16]),
        };
        let b = serialize(vec![("actions".into(), t)]).unwrap();
        let e = decode_step_request(Format::Safetensors, &b, 1, 1).unwrap_err();
        assert_eq!(e.code, ErrorCode::WrongDtype);
    }

    #[test]
    fn reset_request_round_trips() {
        let r = ResetRequest {
            seeds: Some(vec![1, u64::MAX]),
            mask: Some(vec![true, false]),
        };
        for fmt in [Format::Safetensors, Format::Json] {
            let b = encode_reset_request(fmt, &r).unwrap();
            assert_eq!(decode_reset_request(fmt, &b).unwrap(), r);
            let empty = encode_reset_request(fmt, &ResetRequest::default()).unwrap();
            assert_eq!(
                decode_reset_request(fmt, &empty).unwrap(),
                ResetRequest::default()
            );
        }
    }
}
