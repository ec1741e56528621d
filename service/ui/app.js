"use strict";
// The viewer: sample a family scenario or paste one, POST it to /v1/plans, draw the guess the 202 answer carries
// at once and the refined plan when the event stream (/v1/plans/{id}/events) delivers it, with their metrics.
// Query parameters preset the form: family, seed, plane (x-y, x-z, y-z), warm_start (0/1), max_iterations,
// and autosubmit=1 submits the sample on load (for screenshots and browser tests).
// The page's state is #app's data-state: loading, idle, submitting, guess, refined, failed, error.

const API = new URL("../v1/", document.baseURI);
const CONFIG_URL = "config.json";
const SVG_NS = "http://www.w3.org/2000/svg";
const MARGIN = { left: 64, right: 16, top: 14, bottom: 46 };  // around the plot area, for ticks and axis names
const MIN_VIEW = { width: 480, height: 360 };  // drawing size before the page is laid out
const TICK_TARGET = 7;           // about this many grid lines on the longer axis
const PAD_FRACTION = 0.06;       // blank margin around the drawing, a fraction of its extent
const MIN_SPAN = 1e-9;           // extent used for a drawing that is a single point
const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
                 "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];  // matplotlib's tab10, as plot.png
const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);
const LONG_POLL_S = 30;          // the service caps ?wait= at its own limit
const POLL_PAUSE_MS = 250;       // between long-polls, should the service answer at once
const AXES = { x: 0, y: 1, z: 2 };
const CWH_AXIS_NAMES = { x: "x radial", y: "y along-track", z: "z cross-track" };
const VIOLATIONS = ["dynamics", "control", "boundary", "collision", "obstacle"];

const $ = (id) => document.getElementById(id);
const ui = {
  app: $("app"), status: $("status"), form: $("controls"), family: $("family"), seed: $("seed"),
  load: $("load"), scenario: $("scenario"), warmStart: $("warm-start"), maxIterations: $("max-iterations"),
  apiKey: $("api-key"), submit: $("submit"), cancel: $("cancel"), plane: $("plane"),
  showGuess: $("show-guess"), showRefined: $("show-refined"), plot: $("plot"), error: $("error"),
  message: $("message"), summary: $("summary"),
};

let config = { families: [], feasibility_tol: 0 };
let plan = emptyPlan(null);

function emptyPlan(scenario) {
  return { scenario, id: null, guess: null, refined: null, timings: null, stream: null };
}

// ---- talking to the service -------------------------------------------------------------------------------

class ServiceError extends Error {}

function fieldPath(loc) {
  const parts = (loc || []).filter((part, i) => !(i === 0 && part === "body"));
  const path = parts.map((part) => (typeof part === "number" ? `[${part}]` : `.${part}`)).join("");
  return path.replace(/^\./, "") || "request";
}

function describeDetail(detail) {
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) return detail.map((e) => `${fieldPath(e.loc)}: ${e.msg}`).join("\n");
  return JSON.stringify(detail);
}

async function api(path, init = {}) {
  const headers = new Headers(init.headers || {});
  const key = ui.apiKey.value.trim();
  if (key) headers.set("X-API-Key", key);
  let response;
  try {
    response = await fetch(new URL(path, API), { ...init, headers });
  } catch (err) {
    throw new ServiceError(`the service did not answer (${err.message})`);
  }
  const text = await response.text();
  let body = null;
  try {
    body = text ? JSON.parse(text) : null;
  } catch {
    body = null;
  }
  if (!response.ok) {
    const detail = body && body.detail !== undefined ? describeDetail(body.detail) : text;
    throw new ServiceError(`${response.status} ${response.statusText}\n${detail}`.trim());
  }
  return body;
}

// ---- page state -------------------------------------------------------------------------------------------

function setState(state, text) {
  ui.app.dataset.state = state;
  ui.status.textContent = text;
}

function showError(err) {
  ui.error.textContent = err instanceof ServiceError ? err.message : String(err);
  ui.error.hidden = false;
}

function clearError() {
  ui.error.hidden = true;
  ui.error.textContent = "";
}

const shortId = (id) => id.slice(0, 8);

function stopFollowing() {
  if (plan.stream) plan.stream.close();
  plan.stream = null;
}

function showScenario(scenario) {
  stopFollowing();
  plan = emptyPlan(scenario);
  ui.cancel.disabled = true;
  delete ui.app.dataset.planId;
  delete ui.app.dataset.fuelGuess;
  delete ui.app.dataset.fuelRefined;
  fillColumn("guess", null);
  fillColumn("refined", null);
  ui.message.textContent = "";
  ui.summary.textContent = describeScenario(scenario);
  render();
}

function describeScenario(s) {
  if (!s || !Array.isArray(s.agents)) return "";
  const dynamics = s.dynamics && s.dynamics.model === "cwh" ? "CWH" : `double integrator ${spatialDim(s)}-D`;
  const count = (n, what) => `${n} ${what}${n === 1 ? "" : "s"}`;
  return [count(s.agents.length, "agent"), count((s.obstacles || []).length, "obstacle"), dynamics,
          `${count(s.horizon, "step")} of ${num(s.dt)}`].join(" · ");
}

// ---- actions ----------------------------------------------------------------------------------------------

async function loadSample() {
  clearError();
  const family = ui.family.value;
  const seed = ui.seed.value || "0";
  setState("loading", `sampling ${family}, seed ${seed}…`);
  try {
    const query = new URLSearchParams({ family, seed });
    const scenario = await api(`scenarios/sample?${query}`);
    ui.scenario.value = JSON.stringify(scenario, null, 2);
    showScenario(scenario);
    setState("idle", `sample ${family}, seed ${seed}: ready to submit`);
  } catch (err) {
    showError(err);
    setState("error", "could not load the sample");
  }
}

function previewPasted() {
  try {
    const scenario = JSON.parse(ui.scenario.value);
    if (scenario && Array.isArray(scenario.agents)) showScenario(scenario);
  } catch {
    // not JSON (yet): submitting says why
  }
}

function options() {
  const opts = { warm_start: ui.warmStart.checked };
  if (ui.maxIterations.value !== "") opts.max_iterations = Number(ui.maxIterations.value);
  return opts;
}

async function submit(event) {
  if (event) event.preventDefault();
  clearError();
  let scenario;
  try {
    scenario = JSON.parse(ui.scenario.value);
  } catch (err) {
    showError(new ServiceError(`the scenario is not valid JSON: ${err.message}`));
    setState("error", "not submitted");
    return;
  }
  stopFollowing();
  setState("submitting", "submitting…");
  ui.submit.disabled = true;
  try {
    const doc = await api("plans", {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ scenario, options: options() }),
    });
    showScenario(doc.scenario);
    Object.assign(plan, { id: doc.id, guess: doc.guess, timings: doc.timings });
    ui.app.dataset.planId = doc.id;
    ui.app.dataset.fuelGuess = String(doc.guess.metrics.fuel);
    fillColumn("guess", doc.guess);
    ui.message.textContent = doc.guess.message || "";
    render();
    setState("guess", `plan ${shortId(doc.id)} ${doc.status}: guess drawn, refining…`);
    ui.cancel.disabled = false;
    if (TERMINAL.has(doc.status)) finish(doc);
    else follow(doc.id);
  } catch (err) {
    showError(err);
    setState("error", "not submitted");
  } finally {
    ui.submit.disabled = false;
  }
}

function follow(id) {
  // EventSource cannot send headers: with an API key, long-poll the plan instead.
  if (ui.apiKey.value.trim() || typeof EventSource === "undefined") {
    poll(id);
    return;
  }
  const stream = new EventSource(new URL(`plans/${id}/events`, API));
  plan.stream = stream;
  const end = (event) => {
    stream.close();
    finish(JSON.parse(event.data));
  };
  stream.addEventListener("refined", end);
  stream.addEventListener("failed", end);
  stream.onerror = () => {
    // CONNECTING: the browser reconnects by itself; CLOSED: the stream was refused, ask the plan resource.
    if (stream.readyState === EventSource.CLOSED && plan.stream === stream) {
      plan.stream = null;
      poll(id);
    }
  };
}

const pause = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

async function poll(id) {
  while (plan.id === id) {
    let doc;
    try {
      doc = await api(`plans/${id}?wait=${LONG_POLL_S}`);
    } catch (err) {
      if (plan.id === id) {
        showError(err);
        setState("error", `lost plan ${shortId(id)}`);
      }
      return;
    }
    if (TERMINAL.has(doc.status)) {
      finish(doc);
      return;
    }
    await pause(POLL_PAUSE_MS);
  }
}

function finish(doc) {
  if (doc.id !== plan.id) return;
  plan.stream = null;
  ui.cancel.disabled = true;
  plan.timings = doc.timings || plan.timings;
  const label = `plan ${shortId(doc.id)}`;
  if (doc.status === "succeeded" && doc.refined) {
    plan.refined = doc.refined;
    const { metrics, solver } = doc.refined;
    ui.app.dataset.fuelRefined = String(metrics.fuel);
    fillColumn("refined", doc.refined, plan.timings);
    ui.message.textContent = [plan.guess && plan.guess.message, solver.message].filter(Boolean).join("\n");
    render();
    setState("refined", `${label} succeeded: ${solver.status} after ${solver.iterations} SCP iterations, `
                        + (metrics.feasible ? "feasible" : "NOT feasible"));
  } else {
    showError(new ServiceError(`${label} ${doc.status}: ${doc.error || "no reason given"}`));
    setState("failed", `${label} ${doc.status}`);
  }
}

async function cancel() {
  if (!plan.id) return;
  const id = plan.id;
  try {
    const doc = await api(`plans/${id}`, { method: "DELETE" });
    stopFollowing();
    finish(doc);
  } catch (err) {
    showError(err);
  }
}

// ---- the metrics table ------------------------------------------------------------------------------------

function num(x, digits = 4) {
  if (x === null || x === undefined) return "—";
  if (x === 0) return "0";
  const a = Math.abs(x);
  if (a >= 1e-3 && a < 1e6) return String(Number(x.toPrecision(digits)));
  return x.toExponential(1);
}

function ms(x) {
  if (x === null || x === undefined) return "—";
  return `${x < 10 ? x.toFixed(2) : Math.round(x)} ms`;
}

const yesNo = (ok) => ({ text: ok ? "yes" : "no", cls: ok ? "ok" : "bad" });

function metricCells(section) {
  const m = section.metrics;
  const cells = {
    fuel: { text: num(m.fuel) },
    feasible: yesNo(m.feasible),
    "min-agent": { text: num(m.min_agent_distance) },
    "min-obstacle": { text: num(m.min_obstacle_distance) },
  };
  for (const name of VIOLATIONS) {
    const rel = m.relative_violations[name];
    cells[`v-${name}`] = { text: num(rel, 2), cls: rel > config.feasibility_tol ? "bad" : "",
                           title: `raw ${num(m.violations[name], 3)}` };
  }
  return cells;
}

function fillColumn(col, section, timings) {
  let cells = {};
  if (section && col === "guess") {
    cells = { ...metricCells(section), source: { text: section.model || section.source },
              latency: { text: ms(section.latency_ms) } };
  } else if (section) {
    const s = section.solver;
    const t = timings || {};
    cells = { ...metricCells(section), source: { text: s.status, cls: s.status === "converged" ? "ok" : "" },
              latency: { text: ms(t.refine_ms) }, queue: { text: ms(t.queue_ms) }, total: { text: ms(t.total_ms) },
              iterations: { text: `${s.iterations} / ${s.osqp_iterations}` }, warm: yesNo(s.warm_started) };
  }
  for (const td of ui.app.querySelectorAll(`td[data-col="${col}"]`)) {
    const cell = cells[td.dataset.key] || { text: "" };
    td.textContent = cell.text;
    td.className = cell.cls || "";
    td.title = cell.title || "";
  }
}

// ---- drawing ----------------------------------------------------------------------------------------------

function el(name, attrs, parent) {
  const node = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  if (parent) parent.appendChild(node);
  return node;
}

function spatialDim(scenario) {
  if (scenario.dynamics && scenario.dynamics.model === "cwh") return 3;
  return (scenario.dynamics && scenario.dynamics.dim) || 2;
}

function niceStep(span) {
  const raw = span / TICK_TARGET;
  const power = 10 ** Math.floor(Math.log10(raw));
  return [1, 2, 5, 10].find((m) => m * power >= raw) * power;
}

function viewSize() {
  // The drawing's own pixels: text keeps its size, and the equal-unit plot fills the space it is given.
  const box = ui.plot.getBoundingClientRect();
  return { width: Math.round(box.width) || MIN_VIEW.width, height: Math.round(box.height) || MIN_VIEW.height };
}

function frameFor(xs, ys, view) {
  const w = view.width - MARGIN.left - MARGIN.right;
  const h = view.height - MARGIN.top - MARGIN.bottom;
  const lo = (v) => Math.min(...v);
  const hi = (v) => Math.max(...v);
  const span = Math.max(hi(xs) - lo(xs), hi(ys) - lo(ys), MIN_SPAN) * (1 + 2 * PAD_FRACTION);
  const cx = (lo(xs) + hi(xs)) / 2;
  const cy = (lo(ys) + hi(ys)) / 2;
  const scale = Math.min(w, h) / span;  // equal units on both axes
  return {
    scale, view, w, h,
    px: (x) => MARGIN.left + w / 2 + (x - cx) * scale,
    py: (y) => MARGIN.top + h / 2 - (y - cy) * scale,
    x0: cx - w / 2 / scale, x1: cx + w / 2 / scale,
    y0: cy - h / 2 / scale, y1: cy + h / 2 / scale,
    step: niceStep(span),
  };
}

function tickLabel(v, step) {
  const decimals = Math.max(0, -Math.floor(Math.log10(step)));
  return (Math.abs(v) < step / 2 ? 0 : v).toFixed(decimals);
}

function drawAxes(svg, f, names) {
  const grid = el("g", { class: "grid" }, svg);
  const labels = el("g", { class: "ticks" }, svg);
  const bottom = MARGIN.top + f.h;
  const right = MARGIN.left + f.w;
  for (let v = Math.ceil(f.x0 / f.step) * f.step; v <= f.x1; v += f.step) {
    el("line", { x1: f.px(v), x2: f.px(v), y1: MARGIN.top, y2: bottom }, grid);
    el("text", { x: f.px(v), y: bottom + 16, "text-anchor": "middle" }, labels).textContent = tickLabel(v, f.step);
  }
  for (let v = Math.ceil(f.y0 / f.step) * f.step; v <= f.y1; v += f.step) {
    el("line", { x1: MARGIN.left, x2: right, y1: f.py(v), y2: f.py(v) }, grid);
    el("text", { x: MARGIN.left - 6, y: f.py(v) + 4, "text-anchor": "end" }, labels).textContent = tickLabel(v, f.step);
  }
  el("rect", { class: "frame", x: MARGIN.left, y: MARGIN.top, width: f.w, height: f.h }, svg);
  const mid = MARGIN.left + f.w / 2;
  el("text", { class: "axis-name", x: mid, y: f.view.height - 10, "text-anchor": "middle" }, svg).textContent = names[0];
  const yMid = MARGIN.top + f.h / 2;
  el("text", { class: "axis-name", x: 14, y: yMid, "text-anchor": "middle",
               transform: `rotate(-90 14 ${yMid})` }, svg).textContent = names[1];
}

function render() {
  const svg = ui.plot;
  svg.replaceChildren();
  const s = plan.scenario;
  if (!s || !Array.isArray(s.agents) || s.agents.length === 0) return;
  const dim = spatialDim(s);
  ui.plane.disabled = dim < 3;
  const plane = dim < 3 ? "x-y" : ui.plane.value;
  const [a, b] = plane.split("-").map((c) => AXES[c]);
  const cwh = s.dynamics && s.dynamics.model === "cwh";
  const names = plane.split("-").map((c) => (cwh ? CWH_AXIS_NAMES[c] : c));
  const at = (v) => [Number(v[a]) || 0, Number(v[b]) || 0];

  const layers = [];
  if (ui.showGuess.checked && plan.guess) layers.push({ states: plan.guess.states, cls: "guess" });
  if (ui.showRefined.checked && plan.refined) layers.push({ states: plan.refined.states, cls: "refined" });
  const obstacles = (s.obstacles || []).map((o) => ({ c: at(o.center), r: o.radius,
    keep: o.radius + (s.agent_radius || 0) + (s.clearance || 0) }));

  const xs = [];
  const ys = [];
  const add = ([x, y], r = 0) => { xs.push(x - r, x + r); ys.push(y - r, y + r); };
  for (const agent of s.agents) { add(at(agent.start)); add(at(agent.goal)); }
  for (const o of obstacles) add(o.c, o.keep);
  for (const layer of layers) for (const path of layer.states) for (const state of path) add(at(state));
  if (cwh) add([0, 0]);
  const view = viewSize();
  svg.setAttribute("viewBox", `0 0 ${view.width} ${view.height}`);
  const f = frameFor(xs, ys, view);
  drawAxes(svg, f, names);

  const clip = el("clipPath", { id: "plot-area" }, el("defs", {}, svg));
  el("rect", { x: MARGIN.left, y: MARGIN.top, width: f.w, height: f.h }, clip);
  const area = el("g", { "clip-path": "url(#plot-area)" }, svg);
  for (const o of obstacles) {
    el("circle", { class: "keep-out", cx: f.px(o.c[0]), cy: f.py(o.c[1]), r: o.keep * f.scale }, area);
    el("circle", { class: "obstacle", cx: f.px(o.c[0]), cy: f.py(o.c[1]), r: o.r * f.scale }, area);
  }
  if (cwh) {
    el("path", { class: "chief", d: `M${f.px(0) - 7},${f.py(0)}h14M${f.px(0)},${f.py(0) - 7}v14` }, area);
    el("text", { class: "chief-label", x: f.px(0) + 9, y: f.py(0) - 7 }, area).textContent = "chief";
  }
  for (const layer of layers) {
    const g = el("g", { class: layer.cls }, area);
    layer.states.forEach((path, i) => {
      const points = path.map((state) => at(state)).map(([x, y]) => `${f.px(x).toFixed(1)},${f.py(y).toFixed(1)}`);
      const line = el("polyline", { points: points.join(" "), stroke: PALETTE[i % PALETTE.length] }, g);
      el("title", {}, line).textContent = `agent ${i}, ${layer.cls}`;
    });
  }
  const marks = el("g", { class: "marks" }, area);
  s.agents.forEach((agent, i) => {
    const color = PALETTE[i % PALETTE.length];
    const [sx, sy] = at(agent.start);
    const [gx, gy] = at(agent.goal);
    el("rect", { class: "goal", x: f.px(gx) - 5, y: f.py(gy) - 5, width: 10, height: 10, stroke: color }, marks);
    el("title", {}, el("circle", { class: "start", cx: f.px(sx), cy: f.py(sy), r: 5, fill: color }, marks))
      .textContent = `agent ${i} start`;
  });
}

// ---- start ------------------------------------------------------------------------------------------------

function applyQuery(params) {
  if (params.has("family") && config.families.includes(params.get("family"))) ui.family.value = params.get("family");
  if (params.has("seed")) ui.seed.value = params.get("seed");
  if (params.has("plane") && ["x-y", "x-z", "y-z"].includes(params.get("plane"))) ui.plane.value = params.get("plane");
  if (params.has("warm_start")) ui.warmStart.checked = params.get("warm_start") !== "0";
  if (params.has("max_iterations")) ui.maxIterations.value = params.get("max_iterations");
}

async function init() {
  ui.form.addEventListener("submit", submit);
  ui.load.addEventListener("click", loadSample);
  ui.cancel.addEventListener("click", cancel);
  ui.scenario.addEventListener("change", previewPasted);
  for (const control of [ui.plane, ui.showGuess, ui.showRefined]) control.addEventListener("change", render);
  window.addEventListener("resize", render);
  try {
    const response = await fetch(CONFIG_URL);
    config = await response.json();
  } catch (err) {
    showError(new ServiceError(`could not read the viewer's configuration (${err.message})`));
  }
  ui.family.replaceChildren(...config.families.map((family) => new Option(family, family)));
  const params = new URLSearchParams(window.location.search);
  applyQuery(params);
  await loadSample();
  if (params.get("autosubmit") === "1" && ui.app.dataset.state === "idle") await submit();
}

init();
