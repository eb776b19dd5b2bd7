// The page: pick or drop a cloud, upload it (progress), show its points, then the mesh; re-mesh
// on every slider, quality (ensemble) or region change from the cached encoding; downloads; the
// API key on a 401.
//
// Deep link: /?cloud=<id>&resolution=<n>[&ensemble=2|4][&region=xmin,ymin,zmin,xmax,ymax,zmax]
// opens a cloud the service already holds; /?job=<id> follows a job (POST /v1/jobs: surveys
// and scenes, with progress) to its mesh, so a page can be left and come back to. #viewer
// carries data-state (empty|uploading|meshing|mesh|error), data-faces, data-vertices,
// data-resolution, data-ensemble, data-mesh-requests, data-coloured and, for a job, data-job,
// data-job-state and data-job-stages (every stage seen) for scripts and tests.

import { ApiError, call, cloudFormat, forgetKey, jobInfo, jobResultPath, meshPath, onKeyNeeded,
  parseServerTiming, storedKey, storeKey, submitJob, uploadCloud } from "./api.js";
import { boundsOf, readCloud } from "./clouds.js";
import { Viewer } from "./viewer.js";

const $ = (selector) => document.querySelector(selector);
const AXES = ["x", "y", "z"];
const MESH_HEADERS = ["X-Decoder-Queries"];  // shown when the API sends them

const viewerElement = $("#viewer");
const viewer = new Viewer(viewerElement);
const slider = $("#resolution");
const ensembleSelect = $("#ensemble");
const upSelect = $("#up-axis");
const regionInputs = ["min", "max"].flatMap((end) => AXES.map((axis) => $(`#region-${axis}${end}`)));
const state = { cloudId: null, bounds: null, encodeMs: 0, meshAbort: null, meshRequests: 0,
  jobId: null };
const JOB_POLL_MS = 500;
const SURVEY_FORMATS = ["las", "laz"];  // always sent as jobs

function setState(name) {
  viewerElement.dataset.state = name;
  $("#viewer-hint").hidden = name !== "empty";
}

function setStatus(text) {
  $("#status").textContent = text;
}

function showError(error) {
  const box = $("#error");
  box.textContent = error instanceof ApiError ? error.describe() : `Error: ${error.message || error}`;
  box.hidden = false;
}

function clearError() {
  $("#error").hidden = true;
  $("#error").textContent = "";
}

function region() {
  if (!$("#region-on").checked) return null;
  const values = regionInputs.map((input) => Number(input.value));
  return values.every(Number.isFinite) ? values : null;
}

function showRegionBox() {
  const box = region();
  viewer.setRegion(box && { min: box.slice(0, 3), max: box.slice(3) });
}

function fillRegion({ min, max }, values = null) {
  const [lo, hi] = [min, max].map((end) => end.map(Number));
  // Default: the central half of the cloud along every axis.
  const defaults = [0, 1, 2].map((a) => lo[a] + (hi[a] - lo[a]) / 4)
    .concat([0, 1, 2].map((a) => hi[a] - (hi[a] - lo[a]) / 4));
  regionInputs.forEach((input, i) => {
    input.value = values ? values[i] : Number(defaults[i].toPrecision(4));  // a link's box as given
  });
}

function enableControls(enabled) {
  for (const element of [slider, ensembleSelect, $("#region-on"), $("#region-apply"), ...regionInputs,
    ...document.querySelectorAll("#downloads button")]) element.disabled = !enabled;
}

/** Forget the shown cloud (a new upload starts): controls off until the API accepts it. */
function clearCloud() {
  state.meshAbort?.abort();
  state.cloudId = state.bounds = state.jobId = null;
  $("#job-progress").hidden = true;
  for (const key of ["job", "jobState", "jobStages"]) delete viewerElement.dataset[key];
  state.encodeMs = 0;
  enableControls(false);
  $("#cloud-info").hidden = $("#mesh-stats").hidden = true;
  viewer.clearMesh();
  viewer.clearPoints();
  $("#region-on").checked = false;
  viewer.setRegion(null);
}

function showCloud(info, encodingText) {
  state.cloudId = info.id;
  state.bounds = info.bounds;
  $("#cloud-id").textContent = info.id.slice(0, 16);
  $("#cloud-id").title = info.id;
  const strays = info.outliers ? ` (${info.outliers.toLocaleString("en")} left out as strays)` : "";
  $("#cloud-points").textContent = info.points.toLocaleString("en") + strays;
  $("#cloud-cache").textContent = encodingText;
  $("#cloud-info").hidden = false;
  fillRegion(info.bounds);
  // a scene is meshed in tiles whose resolution is a multiple of 8
  slider.step = info.tiles ? "8" : "1";
  if (info.tiles) slider.value = String(Math.max(32, Math.round(slider.value / 8) * 8));
  state.info = info;
  showResolution();
  viewer.setUp(upAxis(info), info.bounds);
  enableControls(true);
}

/** "z" for a cloud the user marked Z-up, a scene (tiles) or a flat one; "y" otherwise. */
function upAxis(info) {
  if (upSelect.value !== "auto") return upSelect.value;
  const [dx, dy, dz] = info.bounds.max.map((hi, axis) => hi - info.bounds.min[axis]);
  return info.tiles || dz < 0.35 * Math.min(dx, dy) ? "z" : "y";
}

/** The slider's value and the voxel it gives (cloud units): a scene's tile span, else the
 * bounding box's largest side, over the resolution. */
function showResolution() {
  $("#resolution-value").textContent = slider.value;
  const info = state.info;
  if (!info) return;
  const side = info.tiles ? info.tiles.span_side
    : Math.max(...info.bounds.max.map((hi, axis) => hi - info.bounds.min[axis]));
  $("#voxel-size").textContent = `· voxel ${(side / Number(slider.value)).toPrecision(3)}`;
}

function updateLink() {
  const query = new URLSearchParams({ cloud: state.cloudId, resolution: slider.value });
  const box = region();
  if (box) query.set("region", box.join(","));
  if (ensembleSelect.value !== "1") query.set("ensemble", ensembleSelect.value);
  if (upSelect.value !== "auto") query.set("up", upSelect.value);
  history.replaceState(null, "", `?${query}`);
}

function showTimings(response) {
  const stages = parseServerTiming(response.headers.get("Server-Timing"));
  const total = stages.find(([name]) => name === "total");
  if (total) stages.push(...stages.splice(stages.indexOf(total), 1));  // the sum goes last
  const longest = Math.max(...stages.filter(([name]) => name !== "total").map(([, ms]) => ms), 1e-9);
  const body = $("#timings tbody");
  body.replaceChildren(...stages.map(([name, ms]) => {
    const row = document.createElement("tr");
    const bar = name === "total" ? "" : `<span class="bar" style="width:${(100 * ms / longest).toFixed(1)}%"></span>`;
    row.innerHTML = `<th></th><td>${ms.toFixed(1)}</td><td class="bars">${bar}</td>`;
    row.firstChild.textContent = name;
    return row;
  }));
  const extras = MESH_HEADERS.filter((name) => response.headers.has(name))
    .map((name) => `${name.replace(/^X-/, "").replaceAll("-", " ").toLowerCase()}: `
      + Number(response.headers.get(name)).toLocaleString("en"));
  $("#mesh-queries").textContent = extras.join(" · ");
  $("#mesh-queries").hidden = !extras.length;
  return total ? total[1] : null;
}

/** GET the mesh at the slider's resolution (and the region, if on) and draw it. */
async function remesh() {
  if (!state.cloudId) return;
  state.meshAbort?.abort();
  const abort = new AbortController();
  state.meshAbort = abort;
  const resolution = Number(slider.value);
  const ensemble = Number(ensembleSelect.value);
  const box = region();
  clearError();
  setState("meshing");
  setStatus(`Meshing at ${resolution}${box ? " (region)" : ""} from the cached encoding…`);
  state.meshRequests += 1;
  viewerElement.dataset.meshRequests = String(state.meshRequests);
  try {
    const response = await call(meshPath(state.cloudId, { resolution, region: box, ensemble }),
      { signal: abort.signal });
    const glb = await response.arrayBuffer();
    if (abort.signal.aborted) return;
    const drawn = await viewer.showMesh(glb);
    const totalMs = showTimings(response);
    $("#mesh-faces").textContent = drawn.faces.toLocaleString("en");
    $("#mesh-vertices").textContent = drawn.vertices.toLocaleString("en");
    // A mesh request never runs the encoder: the encoding comes from the service's cache.
    $("#mesh-cache").textContent = state.encodeMs
      ? `cache: hit (${Math.round(state.encodeMs)} ms encode saved)`
      : "cache: hit (encoding reused)";
    $("#mesh-stats").hidden = false;
    Object.assign(viewerElement.dataset, { faces: drawn.faces, vertices: drawn.vertices, resolution,
      ensemble, coloured: drawn.coloured });
    setState("mesh");
    setStatus(`Mesh at ${resolution}${totalMs === null ? "" : ` in ${Math.round(totalMs)} ms`}.`);
    updateLink();
  } catch (error) {
    if (abort.signal.aborted) return;
    setState("error");
    setStatus("The mesh request failed.");
    showError(error);
  }
}

/** "job running · meshing · 12/40 tiles · about 30 s left" and the bar, from GET /v1/jobs/{id}. */
function showJobProgress(info) {
  const progress = info.progress || {};
  const parts = [`job ${info.state}`, progress.stage];
  if (progress.tiles_total) parts.push(`${progress.tiles_done}/${progress.tiles_total} tiles`);
  if (info.state === "running" && progress.eta_s != null) {
    parts.push(`about ${Math.round(progress.eta_s)} s left`);
  }
  if (progress.workers) parts.push(`${Object.keys(progress.workers).length} worker(s)`);
  $("#job-progress").textContent = parts.filter(Boolean).join(" · ");
  $("#job-progress").hidden = false;
  const bar = $("#upload-progress");
  bar.hidden = false;
  if (progress.tiles_total) bar.value = progress.tiles_done / progress.tiles_total;
  else bar.removeAttribute("value");
  const stages = new Set((viewerElement.dataset.jobStages || "").split(",").filter(Boolean));
  stages.add(progress.stage || info.state);
  Object.assign(viewerElement.dataset, { jobState: info.state, jobStages: [...stages].join(",") });
}

/** Poll the job until it ends, then draw its mesh; the link names the job meanwhile. */
async function followJob(jobId) {
  state.jobId = jobId;
  viewerElement.dataset.job = jobId;
  history.replaceState(null, "", `?${new URLSearchParams({ job: jobId })}`);
  setState("meshing");
  setStatus("The job is running; this page can be closed and the link opened later.");
  let info;
  for (;;) {
    info = await jobInfo(jobId);
    if (state.jobId !== jobId) return;  // another file was opened meanwhile
    showJobProgress(info);
    if (info.state === "finished") break;
    if (info.state === "failed" || info.state === "cancelled") {
      throw new ApiError(info.error?.status || 0, info.error?.error || info.state,
        info.error?.message || `the job was ${info.state}`);
    }
    await new Promise((resolve) => { setTimeout(resolve, JOB_POLL_MS); });
  }
  const response = await call(jobResultPath(jobId));
  const drawn = await viewer.showMesh(await response.arrayBuffer());
  if (state.jobId !== jobId) return;
  state.info = { bounds: drawn.bounds, tiles: info.result?.tiles };
  viewer.setUp(upAxis(state.info), drawn.bounds);  // nothing was shown before: frame the mesh
  $("#upload-progress").hidden = true;
  $("#mesh-faces").textContent = drawn.faces.toLocaleString("en");
  $("#mesh-vertices").textContent = drawn.vertices.toLocaleString("en");
  $("#mesh-cache").textContent = drawn.coloured ? "coloured from the scan" : "from the job";
  $("#mesh-stats").hidden = false;
  Object.assign(viewerElement.dataset, { faces: drawn.faces, vertices: drawn.vertices,
    coloured: drawn.coloured });
  document.querySelector('#downloads button[data-format="glb"]').disabled = false;
  setState("mesh");
  setStatus("The job's mesh.");
}

async function openJob(file) {
  const progress = $("#upload-progress");
  progress.hidden = false;
  progress.value = 0;
  setState("uploading");
  setStatus(`Uploading ${file.name} as a job…`);
  try {
    const job = await submitJob(file, { resolution: Number(slider.value) }, (share) => {
      progress.value = share;
    });
    await followJob(job.id);
  } catch (error) {
    progress.hidden = true;
    setState("error");
    setStatus(`The job for ${file.name} did not give a mesh.`);
    showError(error);
  }
}

async function openFile(file) {
  clearError();
  clearCloud();
  if (SURVEY_FORMATS.includes(cloudFormat(file.name))) $("#as-job").checked = true;
  if ($("#as-job").checked) {
    await openJob(file);
    return;
  }
  const progress = $("#upload-progress");
  progress.hidden = false;
  progress.value = 0;
  setState("uploading");
  setStatus(`Uploading ${file.name}…`);
  const preview = readCloud(file.name, await file.arrayBuffer());
  if (preview) {
    viewer.showPoints(preview);
    viewer.frame(boundsOf(preview));
  }
  try {
    const created = await uploadCloud(file, (share) => {
      progress.value = share;
      if (share >= 1) {
        progress.removeAttribute("value");  // indeterminate while the service encodes
        setStatus(`Encoding ${file.name}…`);
      }
    });
    if (!preview) viewer.frame(created.bounds);
    state.encodeMs = created.encode_ms;
    showCloud(created, created.cached
      ? "cache: hit (encoded before, 0 ms)"
      : `cache: miss (encoded in ${Math.round(created.encode_ms)} ms)`);
    progress.hidden = true;
    await remesh();
  } catch (error) {
    progress.hidden = true;
    setState("error");
    setStatus(`${file.name} was not accepted.`);
    showError(error);
  }
}

async function openDeepLink(params) {
  const cloudId = params.get("cloud");
  setState("meshing");
  setStatus("Opening the linked cloud…");
  try {
    const info = await (await call(`v1/clouds/${encodeURIComponent(cloudId)}`)).json();
    showCloud(info, "cache: hit (held by the service)");
    viewer.frame(info.bounds);
    const box = (params.get("region") || "").split(",").map(Number);
    if (box.length === 6 && box.every(Number.isFinite)) {
      fillRegion(info.bounds, box);
      $("#region-on").checked = true;
      showRegionBox();
    }
    await remesh();
  } catch (error) {
    setState("error");
    setStatus("The linked cloud could not be opened; upload it again.");
    showError(error);
  }
}

let keyAnswer = null;  // the open dialog's answer: calls refused at the same time share it

function askForKey() {
  if (keyAnswer) return keyAnswer;
  const dialog = $("#api-key-dialog");
  const input = $("#api-key-input");
  input.value = "";
  dialog.showModal();
  keyAnswer = new Promise((resolve) => {
    dialog.addEventListener("close", () => {
      const key = input.value.trim();
      const saved = dialog.returnValue === "save" && key !== "";
      if (saved) storeKey(key);
      showKeyState();
      keyAnswer = null;
      resolve(saved);
    }, { once: true });
  });
  return keyAnswer;
}

function showKeyState() {
  $("#api-key-state").hidden = !storedKey();
}

async function download(format) {
  clearError();
  try {
    const response = await call(state.cloudId ? meshPath(state.cloudId, { resolution: slider.value,
      format, region: region(), ensemble: ensembleSelect.value }) : jobResultPath(state.jobId));
    const name = /filename="([^"]+)"/.exec(response.headers.get("Content-Disposition") || "");
    const link = document.createElement("a");
    link.href = URL.createObjectURL(await response.blob());
    link.download = name ? name[1] : `mesh.${format}`;
    link.click();
    setTimeout(() => URL.revokeObjectURL(link.href), 10_000);
  } catch (error) {
    showError(error);
  }
}

function wire() {
  onKeyNeeded(askForKey);
  showKeyState();
  $("#forget-key").addEventListener("click", () => { forgetKey(); showKeyState(); });

  $("#file-input").addEventListener("change", (event) => {
    const [file] = event.target.files;
    if (file) openFile(file);
  });
  const dropZone = $("#drop-zone");
  window.addEventListener("dragover", (event) => { event.preventDefault(); dropZone.classList.add("over"); });
  window.addEventListener("dragleave", () => dropZone.classList.remove("over"));
  window.addEventListener("drop", (event) => {
    event.preventDefault();
    dropZone.classList.remove("over");
    const [file] = event.dataTransfer.files;
    if (file) openFile(file);
  });

  slider.addEventListener("input", showResolution);
  slider.addEventListener("change", remesh);
  ensembleSelect.addEventListener("change", remesh);

  const layers = () => viewer.setVisible({
    mesh: $("#show-mesh").checked, points: $("#show-points").checked,
    wireframe: $("#show-wireframe").checked,
  });
  for (const id of ["#show-mesh", "#show-points", "#show-wireframe"]) $(id).addEventListener("change", layers);

  $("#region-on").addEventListener("change", () => { showRegionBox(); remesh(); });
  for (const input of regionInputs) input.addEventListener("input", showRegionBox);
  $("#region-apply").addEventListener("click", () => {
    $("#region-on").checked = true;
    showRegionBox();
    remesh();
  });
  upSelect.addEventListener("change", () => {
    if (state.info) viewer.setUp(upAxis(state.info), state.info.bounds);
    if (state.cloudId) updateLink();
  });
  for (const button of document.querySelectorAll("#downloads button")) {
    button.addEventListener("click", () => download(button.dataset.format));
  }
}

function start() {
  wire();
  const params = new URLSearchParams(location.search);
  const resolution = Number(params.get("resolution"));
  if (params.has("resolution") && Number.isFinite(resolution)) {
    slider.value = String(Math.round(resolution));  // the range input clamps to 32..512
  }
  showResolution();
  if (["y", "z"].includes(params.get("up"))) upSelect.value = params.get("up");
  if ([...ensembleSelect.options].some((option) => option.value === params.get("ensemble"))) {
    ensembleSelect.value = params.get("ensemble");
  }
  if (params.get("cloud")) openDeepLink(params);
  else if (params.get("job")) {
    followJob(params.get("job")).catch((error) => {
      setState("error");
      setStatus("The linked job could not be followed (finished long ago, or unknown).");
      showError(error);
    });
  }
}

start();
