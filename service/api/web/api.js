// Calls to the SurfR API from the page: the API key, upload progress, errors as the API words them.
//
// Paths are relative ("v1/clouds"), so the page works wherever the service is mounted.
// A stored key goes out as X-API-Key on every call; a 401 asks for one (onKeyNeeded) and retries.

const KEY_STORAGE = "surfr.apiKey";

/** An error response: the API's status, code and message (its JSON error body), shown as is. */
export class ApiError extends Error {
  constructor(status, code, message, detail = null) {
    super(message);
    this.status = status;
    this.code = code;
    this.detail = detail;
  }

  /** "413 too_large: the body is … bytes; …" plus any per-field problems. */
  describe() {
    const fields = (this.detail || []).map((d) => `${(d.loc || []).join(".")}: ${d.msg}`);
    return [`${this.status} ${this.code}: ${this.message}`, ...fields].join("\n");
  }
}

export function storedKey() {
  return localStorage.getItem(KEY_STORAGE);
}

export function storeKey(key) {
  localStorage.setItem(KEY_STORAGE, key);
}

export function forgetKey() {
  localStorage.removeItem(KEY_STORAGE);
}

let askForKey = async () => false;

/** `ask()` resolves true once a new key is stored (retry), false when the user gives up. */
export function onKeyNeeded(ask) {
  askForKey = ask;
}

function withKey(headers = {}) {
  const key = storedKey();
  return key ? { ...headers, "X-API-Key": key } : headers;
}

/** The API's JSON error body {status, error, message, detail}, or the raw text of a proxy's. */
function errorFrom(status, statusText, text) {
  try {
    const body = JSON.parse(text);
    if (body && typeof body.message === "string") {
      return new ApiError(body.status || status, body.error || "error", body.message, body.detail);
    }
  } catch { /* not JSON: a proxy or a server outside the API */ }
  return new ApiError(status, statusText || "error", text.trim().slice(0, 300) || "no message");
}

/** fetch() with the key; resolves to the Response when it is 2xx, else throws an ApiError. */
export async function call(path, { method = "GET", headers = {}, body, signal } = {}) {
  for (;;) {
    const response = await fetch(path, { method, body, signal, headers: withKey(headers) });
    if (response.status === 401 && await askForKey()) continue;
    if (!response.ok) throw errorFrom(response.status, response.statusText, await response.text());
    return response;
  }
}

function uploadOnce(file, onProgress, path = "v1/clouds", raw = false) {
  return new Promise((resolve, reject) => {
    const request = new XMLHttpRequest();
    request.open("POST", path);
    for (const [name, value] of Object.entries(withKey())) request.setRequestHeader(name, value);
    request.upload.onprogress = (event) => {
      if (event.lengthComputable) onProgress(event.loaded / event.total);
    };
    request.upload.onload = () => onProgress(1);
    request.onload = () => resolve(request);
    request.onerror = () => reject(new ApiError(0, "network_error",
      "the service did not answer (is it running, and is the body within its upload limit?)"));
    if (raw) {
      request.setRequestHeader("Content-Type", "application/octet-stream");
      request.send(file);  // streamed to the job spool as it arrives
      return;
    }
    const form = new FormData();
    form.append("file", file, file.name);
    request.send(form);
  });
}

/** POST /v1/clouds with upload progress (0..1); resolves to {id, points, outliers, bounds, encode_ms, cached, …}. */
export async function uploadCloud(file, onProgress) {
  return await sendFile(file, onProgress, "v1/clouds", false);
}

/** The file's cloud format from its name ("survey.LAZ" → "laz"). */
export function cloudFormat(name) {
  return (/\.([a-z0-9]+)$/i.exec(name) || ["", ""])[1].toLowerCase();
}

/** POST /v1/jobs with the file as the raw body (upload progress 0..1); resolves to the job. */
export async function submitJob(file, { resolution, format = "glb" }, onProgress) {
  const query = new URLSearchParams({ resolution: String(resolution), format,
    input_format: cloudFormat(file.name) });
  return await sendFile(file, onProgress, `v1/jobs?${query}`, true);
}

async function sendFile(file, onProgress, path, raw) {
  for (;;) {
    const request = await uploadOnce(file, onProgress, path, raw);
    if (request.status === 401 && await askForKey()) continue;
    if (request.status < 200 || request.status >= 300) {
      throw errorFrom(request.status, request.statusText, request.responseText);
    }
    return JSON.parse(request.responseText);
  }
}

/** The query string of a mesh request; `region` is six numbers or null (the whole cloud),
 * `ensemble` the number of rotated encodings averaged (1: the single model). */
export function meshPath(cloudId, { resolution, format = "glb", region = null, ensemble = 1 }) {
  const query = new URLSearchParams({ resolution: String(resolution), format });
  if (region) query.set("region", region.join(","));
  if (Number(ensemble) > 1) query.set("ensemble", String(ensemble));
  return `v1/clouds/${encodeURIComponent(cloudId)}/mesh?${query}`;
}

/** "grid;dur=1.2, knn;dur=3.4" to [["grid", 1.2], ["knn", 3.4]] (milliseconds). */
export function parseServerTiming(header) {
  if (!header) return [];
  return header.split(",").map((entry) => {
    const [name, ...params] = entry.trim().split(";");
    const duration = params.map((p) => p.trim()).find((p) => p.startsWith("dur="));
    return [name.trim(), duration ? Number(duration.slice(4)) : NaN];
  }).filter(([name]) => name);
}

/** GET /v1/jobs/{id}: {id, state, progress: {stage, tiles_done, tiles_total, eta_s}, error, …}. */
export async function jobInfo(jobId) {
  return await (await call(`v1/jobs/${encodeURIComponent(jobId)}`)).json();
}

export function jobResultPath(jobId) {
  return `v1/jobs/${encodeURIComponent(jobId)}/result`;
}
