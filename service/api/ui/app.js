// DeepSim web page: the public HTTP API only (GET /v1/models, POST /v1/jobs, GET /v1/jobs/...),
// with the X-API-Key header when the user gives a key. No build step, no dependencies.
"use strict";

const $ = (id) => document.getElementById(id);
const FINISHED = new Set(["successful", "failed", "dismissed"]);
const KEY_STORE = "deepsim.api_key";
let models = [];
let polling = null;

function headers() {
  const key = $("api_key").value.trim();
  return key ? { "X-API-Key": key } : {};
}

async function api(path, options = {}) {
  const resp = await fetch(path, { ...options, headers: { ...headers(), ...(options.headers || {}) } });
  if (!resp.ok) throw await problem(resp);
  return resp;
}

// An error answer (problem+json) as an Error carrying the faulty field and every reason.
async function problem(resp) {
  let body = null;
  try { body = await resp.json(); } catch (_) { /* not JSON */ }
  const err = new Error(body && body.detail ? body.detail : `${resp.status} ${resp.statusText}`);
  err.status = resp.status;
  err.field = body ? body.field : null;
  err.reasons = body && body.errors ? body.errors : (body && body.field ? [{ field: body.field, reason: body.detail }] : []);
  err.title = body && body.title ? body.title : resp.statusText;
  err.retryAfter = resp.headers.get("Retry-After");
  return err;
}

function clearError() {
  $("error").hidden = true;
  $("error").textContent = "";
  document.querySelectorAll("[aria-invalid=true]").forEach((el) => el.removeAttribute("aria-invalid"));
}

function showError(err) {
  const lines = [];
  if (err.status === 401) {
    lines.push("The service needs an API key: enter it under Access and try again.");
    $("api_key").setAttribute("aria-invalid", "true");
  } else if (err.reasons && err.reasons.length) {
    for (const r of err.reasons) {
      const input = r.field ? document.querySelector(`[name="${r.field}"]`) : null;
      const label = input && input.closest("label") ? input.closest("label").firstChild.textContent.trim() : r.field;
      if (input) input.setAttribute("aria-invalid", "true");
      lines.push(label ? `${label}: ${r.reason}` : r.reason);
    }
  } else {
    lines.push(err.message);
  }
  if (err.status === 429 || err.status === 503) {
    lines.push(`The service is busy${err.retryAfter ? `; try again in ${err.retryAfter} s` : ""}.`);
  }
  $("error").textContent = `${err.title || "Error"}: ` + lines.join("\n");
  $("error").hidden = false;
}

function fillSimilarities() {
  const m = models.find((x) => x.name === $("model").value);
  const sims = m ? m.similarities : ["cosine"];
  const precs = m && m.precisions ? m.precisions : ["fp32"];
  const sim = $("similarity");
  const def = m ? m.default_similarity : "cosine";
  const moved = m && m.moved ? m.moved[def] : undefined;  // an old spelling: it runs another model
  sim.replaceChildren(new Option(`model default (${moved ? `runs model ${moved}` : def})`, ""),
    ...sims.map((s) => new Option(s, s)));
  sim.disabled = m && m.name === "ncc";
  $("precision").replaceChildren(...precs.map((p) => new Option(p, p)));
  $("precision").disabled = precs.length < 2;
}

async function loadModels() {
  try {
    const body = await (await api("/v1/models")).json();
    models = body.models;
    $("model").replaceChildren(...models.map((m) => {
      const o = new Option(m.default ? `${m.name} (default)` : m.name, m.name);
      o.selected = m.default;
      return o;
    }));
    fillSimilarities();
  } catch (err) {
    showError(err);
  }
}

function formData() {
  const fd = new FormData();
  for (const id of ["left", "right", "left_mask", "right_mask"]) {
    const f = $(id).files[0];
    if (f) fd.append(id, f, f.name);
  }
  for (const id of ["disp_min", "disp_max", "model", "similarity", "precision"]) {
    const el = $(id);
    if (!el.disabled && el.value !== "") fd.append(id, el.value);
  }
  return fd;
}

async function submit(ev) {
  ev.preventDefault();
  clearError();
  for (const id of ["left", "right"]) {
    if (!$(id).files.length) {
      $(id).setAttribute("aria-invalid", "true");
      showError({ title: "Missing input", message: `choose the ${id} image` });
      return;
    }
  }
  localStorage.setItem(KEY_STORE, $("api_key").value);
  $("submit").disabled = true;
  try {
    const job = await (await api("/v1/jobs", { method: "POST", body: formData() })).json();
    showJob(job);
    watch(job.id);
  } catch (err) {
    showError(err);
  } finally {
    $("submit").disabled = false;
    refreshRecent();
  }
}

function showJob(job) {
  $("job").hidden = false;
  $("job-id").textContent = job.id;
  $("job-status").textContent = job.status;
  $("job-status").className = `status ${job.status}`;
  const detail = job.status === "failed" ? job.error : job.stage;
  $("job-stage").textContent = detail ? `— ${detail}` : "";
  $("job-progress").value = job.progress;
}

function watch(id) {
  if (polling) clearTimeout(polling);
  $("result").hidden = true;
  const tick = async () => {
    try {
      const job = await (await api(`/v1/jobs/${id}`)).json();
      showJob(job);
      if (!FINISHED.has(job.status)) {
        polling = setTimeout(tick, 400);
        return;
      }
      refreshRecent();
      if (job.status === "successful") await showResult(id);
    } catch (err) {
      showError(err);
    }
  };
  tick();
}

async function showResult(id) {
  const base = `/v1/jobs/${id}/results`;
  const png = await (await api(`${base}/preview.png`)).blob();
  const img = $("preview");
  if (img.src.startsWith("blob:")) URL.revokeObjectURL(img.src);
  img.src = URL.createObjectURL(png);
  const link = $("download");
  link.href = `${base}/bundle.zip`;
  link.download = `${id}-bundle.zip`;
  $("result").hidden = false;
}

// The download link names the real URL; with an API key the file is fetched with the header.
async function download(ev) {
  if (!$("api_key").value.trim()) return;
  ev.preventDefault();
  try {
    const blob = await (await api(ev.currentTarget.getAttribute("href"))).blob();
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = ev.currentTarget.download;
    a.click();
    setTimeout(() => URL.revokeObjectURL(a.href), 10000);
  } catch (err) {
    showError(err);
  }
}

async function refreshRecent() {
  try {
    const body = await (await api("/v1/jobs?limit=10")).json();
    const rows = body.jobs.map((j) => {
      const tr = document.createElement("tr");
      const cells = [j.id, j.status, `${Math.round(j.progress)}%`, j.created.replace("T", " ").slice(0, 19)];
      for (const [i, text] of cells.entries()) {
        const td = document.createElement("td");
        td.textContent = text;
        if (i === 1) td.className = `status ${j.status}`;
        tr.append(td);
      }
      const td = document.createElement("td");
      if (j.status === "successful") {
        const a = document.createElement("a");
        a.href = "#";
        a.textContent = "show";
        a.addEventListener("click", (e) => { e.preventDefault(); showJob(j); watch(j.id); });
        td.append(a);
      }
      tr.append(td);
      return tr;
    });
    $("recent").tBodies[0].replaceChildren(...rows);
    $("recent-empty").hidden = rows.length > 0;
  } catch (_) {
    /* the form shows errors; the list stays as it was */
  }
}

async function version() {
  try {
    const body = await (await fetch("/healthz")).json();
    $("version").textContent = `version ${body.version}`;
  } catch (_) { /* offline */ }
}

document.addEventListener("DOMContentLoaded", () => {
  $("api_key").value = localStorage.getItem(KEY_STORE) || "";
  $("model").addEventListener("change", fillSimilarities);
  $("match-form").addEventListener("submit", submit);
  $("download").addEventListener("click", download);
  $("api_key").addEventListener("change", () => { localStorage.setItem(KEY_STORE, $("api_key").value); loadModels(); refreshRecent(); });
  version();
  loadModels();
  refreshRecent();
  setInterval(refreshRecent, 5000);
});
