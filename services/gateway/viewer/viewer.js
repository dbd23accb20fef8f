// toolsight web viewer: plain JS against the gateway's /v1 API (same origin, no build step).
"use strict";

const $ = (sel) => document.querySelector(sel);
// API paths relative to the page (/viewer/ -> /), so the viewer also works behind a path prefix
const BASE = new URL("..", location.href);
const url = (path) => new URL(path.replace(/^\//, ""), BASE).href;
const TERMINAL = new Set(["done", "failed", "cancelled", "expired"]);
const state = {
  jobId: null, // the selected job
  shownJob: null, // the job whose overlays are on the page ("<id>|<coarse>")
  cards: new Map(), // instrument id -> card element
};

class ApiError extends Error {
  constructor(status, detail) {
    const msg = detail && typeof detail === "object"
      ? [detail.field, detail.message].filter(Boolean).join(": ") || JSON.stringify(detail)
      : String(detail);
    super(`HTTP ${status}: ${msg}`);
    this.status = status;
  }
}

// With API keys configured on the gateway, the key typed into the header is sent on every call.
const apiKey = () => sessionStorage.getItem("toolsight-api-key") || "";
function authed(opts = {}) {
  const key = apiKey();
  return key ? { ...opts, headers: { ...(opts.headers || {}), "X-API-Key": key } } : opts;
}

async function api(path, opts = {}) {
  const resp = await fetch(url(path), authed(opts));
  const text = await resp.text();
  let body = null;
  try { body = text ? JSON.parse(text) : null; } catch (_) { body = text; }
  if (!resp.ok) throw new ApiError(resp.status, body && body.detail !== undefined ? body.detail : body);
  return body;
}

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c);
  return e;
}

function chip(status) { return el("span", { class: `chip st-${status}`, text: status }); }
const fmt = (x, d = 2) => (x === null || x === undefined || Number.isNaN(x) ? "–" : Number(x).toFixed(d));
const ago = (t) => {
  const s = Math.max(0, Date.now() / 1000 - t);
  return s < 60 ? `${s.toFixed(0)} s ago` : s < 3600 ? `${(s / 60).toFixed(0)} min ago` : `${(s / 3600).toFixed(1)} h ago`;
};

// --- health --------------------------------------------------------------------------------
async function refreshHealth() {
  const h = $("#health");
  try {
    await api("/readyz");
    h.textContent = "gateway ready";
    h.className = "chip ok";
  } catch (e) {
    h.textContent = `gateway not ready (${e.message})`;
    h.className = "chip bad";
  }
}

// --- instruments ---------------------------------------------------------------------------
function instrumentCard(m) {
  let card = state.cards.get(m.id);
  if (!card) {
    card = el("div", { class: "card", "data-id": m.id });
    card.append(
      el("div", { class: "noimg", text: "templates rendering…" }),
      el("div", { class: "name" }),
      el("div", { class: "meta" }),
      el("div", { class: "bar" }, el("div")),
    );
    state.cards.set(m.id, card);
  }
  card.querySelector(".name").replaceChildren(`${m.name} `, chip(m.status));
  const d = m.models_info && m.models_info.diameter ? `, ⌀ ${fmt(m.models_info.diameter, 1)} mm` : "";
  card.querySelector(".meta").textContent = `obj_id ${m.obj_id}${d} · ${m.id}` + (m.error ? ` · ${m.error}` : "");
  card.querySelector(".bar > div").style.width = `${Math.round(100 * (m.progress || 0))}%`;
  const slot = card.firstChild;
  if (m.status === "ready" && slot.tagName !== "IMG" && !card.dataset.loading) {
    card.dataset.loading = "1";
    fetch(url(`/v1/instruments/${m.id}/preview.png`), authed())
      .then((r) => (r.ok ? r.blob() : Promise.reject(new Error(`HTTP ${r.status}`))))
      .then((blob) => {
        const img = el("img", { class: "preview", alt: `${m.name} templates` });
        img.src = URL.createObjectURL(blob);
        card.firstChild.replaceWith(img);
      })
      .catch((e) => { card.firstChild.textContent = `no preview (${e.message})`; })
      .finally(() => { delete card.dataset.loading; });
  } else if (m.status === "failed" && slot.tagName !== "IMG") {
    slot.textContent = "registration failed";
  }
  return card;
}

// Fill the list `sel` with one `render(item)` per item of the JSON list at `path`; an `empty`
// line when there is none, the error when the call fails (lines of tag `tag`).
async function showList(sel, path, tag, empty, render) {
  try {
    const items = await api(path);
    const lines = items.length ? items.map(render) : [el(tag, { class: "empty", text: empty })];
    $(sel).replaceChildren(...lines);
  } catch (e) {
    $(sel).replaceChildren(el(tag, { class: "status error", text: e.message }));
  }
}

function refreshInstruments() {
  return showList("#instruments", "/v1/instruments", "p", "no instrument registered", instrumentCard);
}

// --- jobs ----------------------------------------------------------------------------------
function jobLine(j) {
  const li = el("li", { class: "job" + (j.job_id === state.jobId ? " selected" : ""), "data-job": j.job_id },
    chip(j.status),
    el("span", { class: "mono", text: j.job_id }),
    el("span", { class: "meta", text: `${j.cam_ids.length} views · ${j.instruments.join(", ")}` }),
    el("span", { class: "when", text: ago(j.created_at) }));
  li.addEventListener("click", () => selectJob(j.job_id));
  return li;
}

function refreshJobs() {
  return showList("#jobs", "/v1/jobs?limit=20", "li", "no job yet", jobLine);
}

function selectJob(jobId) {
  state.jobId = jobId;
  state.shownJob = null;
  history.replaceState(null, "", `#job=${encodeURIComponent(jobId)}`);
  $("#job-id").textContent = jobId;
  $("#overlays").replaceChildren();
  $("#poses").hidden = true;
  for (const li of document.querySelectorAll("#jobs li.job")) {
    li.classList.toggle("selected", li.dataset.job === jobId);
  }
  refreshJob();
}

function poseRow(inst) {
  const T = inst.T_world_from_obj;
  const withPose = inst.views.filter((v) => v.T_cam_from_obj).map((v) => v.cam_id);
  const res = inst.views.map((v) => v.contour_residual_px).filter((r) => r !== null && r !== undefined);
  const median = res.length ? res.sort((a, b) => a - b)[Math.floor(res.length / 2)] : null;
  return el("tr", {},
    el("td", { text: String(inst.instance_id) }),
    el("td", { text: `${inst.name} (${inst.obj_id})` }),
    el("td", {}, chip(inst.status)),
    el("td", { text: fmt(inst.score, 3) }),
    el("td", { text: fmt(inst.detection_score, 3) }),
    el("td", { text: T ? T.t_mm.map((v) => fmt(v, 1)).join(", ") : "–" }),
    el("td", { text: T ? T.quaternion_xyzw.map((v) => fmt(v, 3)).join(", ") : "–" }),
    el("td", { text: withPose.join(" ") || "–" }),
    el("td", { text: fmt(median, 2) }));
}

async function loadOverlay(fig, path) {
  try {
    const resp = await fetch(url(path), authed());
    if (!resp.ok) {
      let msg = `HTTP ${resp.status}`;
      try { const b = await resp.json(); msg += `: ${b.detail.message || JSON.stringify(b.detail)}`; } catch (_) { /* not JSON */ }
      throw new Error(msg);
    }
    const blob = await resp.blob();
    const img = el("img", { class: "overlay", alt: fig.dataset.caption });
    await new Promise((ok, bad) => {
      img.onload = ok;
      img.onerror = () => bad(new Error("not a decodable image"));
      img.src = URL.createObjectURL(blob);
    });
    const link = el("a", { href: img.src, target: "_blank", title: "full size" }, img);
    fig.querySelector(".placeholder").replaceWith(link);
    fig.classList.add("overlay-loaded");
  } catch (e) {
    fig.classList.add("overlay-error");
    fig.querySelector(".placeholder").textContent = e.message;
  }
}

function showResult(job) {
  const r = job.result;
  const tbody = $("#poses tbody");
  tbody.replaceChildren(...r.instances.map(poseRow));
  $("#poses").hidden = r.instances.length === 0;
  const coarse = $("#show-coarse").checked;
  const key = `${job.job_id}|${coarse}`;
  if (state.shownJob === key) return;
  state.shownJob = key;
  const cams = (r.diagnostics && r.diagnostics.cam_ids) || [];
  const box = $("#overlays");
  box.replaceChildren();
  for (const cam of cams) {
    const caption = `camera ${cam}`;
    const fig = el("figure", { "data-cam": String(cam), "data-caption": caption },
      el("div", { class: "placeholder", text: "rendering overlay…" }),
      el("figcaption", { text: caption }));
    box.append(fig);
    const q = coarse ? "?coarse=true" : "";
    loadOverlay(fig, `/v1/jobs/${encodeURIComponent(job.job_id)}/views/${cam}/overlay.png${q}`);
  }
}

async function refreshJob() {
  const jobId = state.jobId;
  if (!jobId) return;
  const status = $("#job-status");
  try {
    const job = await api(`/v1/jobs/${encodeURIComponent(jobId)}`);
    if (jobId !== state.jobId) return;
    if (job.status === "done") {
      const t = job.result.timings_s.total;
      status.textContent = `done: ${job.result.instances.length} instance(s) in ${fmt(t, 2)} s`;
      status.className = "status";
      showResult(job);
      refreshJobs();
      return;
    }
    status.textContent = job.status + (job.error ? `: ${job.error}` : "…");
    status.className = job.status === "failed" ? "status error" : "status";
    if (!TERMINAL.has(job.status)) setTimeout(refreshJob, 700);
    else refreshJobs();
  } catch (e) {
    status.textContent = e.message;
    status.className = "status error";
  }
}

// --- run: demo and upload ------------------------------------------------------------------
async function runDemo() {
  const btn = $("#run-demo");
  const status = $("#demo-status");
  btn.disabled = true;
  status.className = "status";
  status.textContent = "setting up the demo scene…";
  try {
    for (let i = 0; i < 900; i++) {
      const d = await api("/v1/demo", { method: "POST" });
      if (d.status === "queued") {
        status.textContent = `queued job ${d.job_id}`;
        selectJob(d.job_id);
        refreshJobs();
        return;
      }
      status.textContent = "rendering templates: " +
        d.instruments.map((m) => `${m.name} ${Math.round(100 * m.progress)} %`).join(", ");
      refreshInstruments();
      await new Promise((ok) => setTimeout(ok, 1000));
    }
    throw new Error("the demo instruments did not become ready in 15 min");
  } catch (e) {
    status.textContent = e.message;
    status.className = "status error";
  } finally {
    btn.disabled = false;
  }
}

async function upload(ev) {
  ev.preventDefault();
  const status = $("#upload-status");
  status.className = "status";
  try {
    const text = $("#request-json").value.trim();
    if (!text) throw new Error("request JSON: empty");
    JSON.parse(text); // a clear error here rather than the gateway's
    const files = $("#frames").files;
    if (!files.length) throw new Error("images: choose rgb_<cam_id> files");
    const form = new FormData();
    form.append("request", text);
    for (const f of files) form.append(f.name.replace(/\.[^.]+$/, ""), f, f.name);
    status.textContent = "uploading…";
    const acc = await api("/v1/jobs/estimate", { method: "POST", body: form });
    status.textContent = `queued job ${acc.job_id}`;
    selectJob(acc.job_id);
    refreshJobs();
  } catch (e) {
    status.textContent = e.message;
    status.className = "status error";
  }
}

function start() {
  const keyBox = $("#api-key");
  keyBox.value = apiKey();
  keyBox.addEventListener("change", () => {
    sessionStorage.setItem("toolsight-api-key", keyBox.value.trim());
    state.cards.clear();
    refreshInstruments();
    refreshJobs();
  });
  $("#run-demo").addEventListener("click", runDemo);
  $("#upload-form").addEventListener("submit", upload);
  $("#show-coarse").addEventListener("change", () => { state.shownJob = null; refreshJob(); });
  const m = location.hash.match(/job=([^&]+)/);
  if (m) selectJob(decodeURIComponent(m[1]));
  const tick = () => { refreshHealth(); refreshInstruments(); refreshJobs(); };
  tick();
  setInterval(tick, 2500);
}

document.addEventListener("DOMContentLoaded", start);
