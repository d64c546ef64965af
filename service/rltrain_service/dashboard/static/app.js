// The dashboard: a hash-routed page over the public API. #/jobs (the list), #/jobs/<id> (one job, live),
// #/submit (a form generated from GET /agents and GET /envs). No framework and no inline script (the page's
// Content-Security-Policy forbids it); elements are built with h(), text is never parsed as HTML.

import * as api from "./api.js";
import { lineChart } from "./charts.js";
import { comparePage, groupPage, listPage, sweepPage } from "./compare.js";

const app = document.getElementById("app");
const signOut = document.getElementById("sign-out");
let leave = []; // what the current page must stop when another one opens (timers, sockets, charts)
let auth = null; // "off" (the server asks for no key) or "key", once known

const ACTION_ARROWS = ["↑", "→", "↓", "←"]; // GridWorld's up, right, down, left
const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);

export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (name.startsWith("on")) el.addEventListener(name.slice(2), value);
    else if (name === "dataset") Object.assign(el.dataset, value);
    else el.setAttribute(name, value === true ? "" : value);
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined || child === false) continue;
    el.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return el;
}

function show(...children) {
  app.replaceChildren(...children);
}

const number = (x, digits = 1) => (x === null || x === undefined ? "—" : Number(x).toFixed(digits));

function age(iso) {
  const seconds = Math.max(0, (Date.now() - new Date(iso).getTime()) / 1000);
  if (seconds < 60) return `${Math.round(seconds)} s`;
  if (seconds < 3600) return `${Math.round(seconds / 60)} min`;
  if (seconds < 86400) return `${Math.round(seconds / 3600)} h`;
  return `${Math.round(seconds / 86400)} d`;
}

function statusBadge(status, id) {
  return h("span", { class: `status status-${status}`, id, dataset: { status } }, status);
}

function problem(error) {
  return h("p", { class: "error", role: "alert" }, error instanceof Error ? error.message : String(error));
}

// Sign-in: ask for a key once (unless the server runs without auth), keep it in this tab only.

async function signedIn() {
  if (auth !== null) return true;
  const verdict = await api.checkKey(api.key());
  if (verdict === "ok") {
    auth = api.key() ? "key" : "off";
    signOut.hidden = auth !== "key";
    return true;
  }
  api.setKey(null);
  signInPage(verdict === "wrong" ? "The stored key is no longer accepted; sign in again." : null);
  return false;
}

function signInPage(message) {
  const input = h("input", { id: "api-key", type: "password", autocomplete: "current-password", required: true,
                             placeholder: "rlt_…", "aria-label": "API key" });
  const status = h("p", { id: "sign-in-error", class: "error", role: "alert" }, message || "");
  const form = h("form", { id: "sign-in", class: "card narrow", onsubmit: async (event) => {
    event.preventDefault();
    status.textContent = "";
    const candidate = input.value.trim();
    try {
      if ((await api.checkKey(candidate)) !== "ok") {
        status.textContent = "That key was not accepted: check it and try again.";
        input.select();
        return;
      }
    } catch (error) {
      status.textContent = error.message;
      return;
    }
    api.setKey(candidate);
    auth = "key";
    signOut.hidden = false;
    route();
  } },
    h("h1", {}, "Sign in"),
    h("label", { for: "api-key" }, "API key"), input,
    h("button", { type: "submit" }, "Sign in"),
    status,
    h("p", { class: "hint" }, "The key stays in this tab (session storage) and is sent only to this server."));
  show(form);
  input.focus();
}

signOut.addEventListener("click", () => {
  api.setKey(null);
  auth = null;
  signOut.hidden = true;
  route();
});

// The jobs list: filters, pages of 50, refreshed every 2 s.

function jobsPage(query) {
  const filters = { status: query.get("status") || "", agent: query.get("agent") || "", env: query.get("env") || "",
                    tag: query.get("tag") || "" };
  const cursors = [null];
  const body = h("tbody", { id: "jobs-body" });
  const note = h("p", { class: "hint", id: "jobs-note" });
  const older = h("button", { type: "button", id: "older", onclick: () => { cursors.push(next); load(); } }, "Older");
  const newer = h("button", { type: "button", id: "newer", onclick: () => { cursors.pop(); load(); } }, "Newer");
  let next = null;

  const statusSelect = h("select", { id: "filter-status", "aria-label": "Status" },
    ["", "queued", "running", "paused", "succeeded", "failed", "cancelled"].map((s) =>
      h("option", { value: s, selected: s === filters.status }, s || "any status")));
  const agentInput = h("input", { id: "filter-agent", placeholder: "agent", value: filters.agent, "aria-label": "Agent" });
  const envInput = h("input", { id: "filter-env", placeholder: "env", value: filters.env, "aria-label": "Environment" });
  const tagInput = h("input", { id: "filter-tag", placeholder: "tag", value: filters.tag, "aria-label": "Tag" });
  const apply = () => {
    const params = new URLSearchParams();
    if (statusSelect.value) params.set("status", statusSelect.value);
    if (agentInput.value.trim()) params.set("agent", agentInput.value.trim());
    if (envInput.value.trim()) params.set("env", envInput.value.trim());
    if (tagInput.value.trim()) params.set("tag", tagInput.value.trim());
    location.hash = `#/jobs${params.toString() ? `?${params}` : ""}`;
  };
  const form = h("form", { class: "filters", onsubmit: (e) => { e.preventDefault(); apply(); } },
    statusSelect, agentInput, envInput, tagInput, h("button", { type: "submit" }, "Filter"));
  const selected = new Set();
  const compare = h("button", { type: "button", id: "compare", disabled: true, onclick: () => {
    location.hash = `#/compare?jobs=${[...selected].join(",")}&kind=episode&metric=return`;
  } }, "Compare selected");
  body.addEventListener("change", (event) => {
    const box = event.target;
    if (box.matches("input[type=checkbox]")) {
      if (box.checked) selected.add(box.value);
      else selected.delete(box.value);
      compare.disabled = selected.size < 2;
    }
  });

  async function load() {
    try {
      const page = await api.get("/jobs", { ...filters, limit: 50, cursor: cursors[cursors.length - 1] });
      next = page.next_cursor;
      body.replaceChildren(...page.data.map((job) => jobRow(job, selected.has(job.id))));
      note.textContent = page.data.length ? "" : "No jobs yet: submit one.";
      older.disabled = !next;
      newer.disabled = cursors.length === 1;
    } catch (error) {
      note.textContent = error.message;
    }
  }

  show(h("section", {},
    h("h1", {}, "Jobs"), form,
    h("div", { class: "table-wrap" }, h("table", { id: "jobs" },
      h("thead", {}, h("tr", {}, ["", "Job", "Status", "Agent", "Env", "Progress", "Best eval", "Last eval", "Age"]
        .map((t) => h("th", { scope: "col" }, t)))), body)),
    note, h("div", { class: "paging" }, newer, older, compare)));
  load();
  const timer = setInterval(load, 2000);
  leave.push(() => clearInterval(timer));
}

function jobRow(job, checked) {
  const fraction = job.progress.fraction || 0;
  return h("tr", { dataset: { jobId: job.id } },
    h("td", {}, h("input", { type: "checkbox", value: job.id, checked, "aria-label": `Select ${job.id}` })),
    h("td", {}, h("a", { href: `#/jobs/${job.id}` }, job.name || job.id)),
    h("td", {}, statusBadge(job.status), job.status === "queued" && job.queued_reason
      ? h("span", { class: "hint waiting", title: job.queued_reason }, " waiting for room") : ""),
    h("td", {}, job.agent), h("td", {}, job.env),
    h("td", {}, h("progress", { max: 1, value: fraction, "aria-label": `${Math.round(fraction * 100)} %` })),
    h("td", { class: "num" }, number(job.result.best_eval_return)),
    h("td", { class: "num" }, number(job.result.last_eval_return)),
    h("td", {}, age(job.created_at)));
}

// One job: its charts (live over the events socket while it trains), status, spec, checkpoints, log.

const TRAIN_METRICS = ["pg_loss", "v_loss", "loss", "entropy", "approx_kl", "epsilon", "learning_rate",
                       "steps_per_second"];
// The log lines a job's page lists at most (the newest); the API keeps every one.
const LOG_LINES = 5000;

async function jobPage(jobId) {
  let job;
  try {
    job = await api.get(`/jobs/${jobId}`);
  } catch (error) {
    show(h("section", {}, h("h1", {}, "Job"), problem(error)));
    return;
  }
  const statusEl = h("span", { id: "job-status-holder" }, statusBadge(job.status, "job-status"));
  const progress = h("progress", { id: "job-progress", max: 1, value: job.progress.fraction || 0 });
  const eta = h("span", { id: "job-eta", class: "hint" });
  const message = h("p", { id: "job-message", role: "status" });
  const waiting = h("p", { id: "job-waiting", class: "hint" });
  const act = (name) => async () => {
    message.textContent = "";
    try {
      const changed = await api.post(`/jobs/${jobId}/${name}`);
      if (name === "clone") {
        location.hash = `#/jobs/${changed.id}`;
        return;
      }
      render(changed);
      message.textContent = `${name} requested`;
    } catch (error) {
      message.textContent = error.message;
    }
  };
  const buttons = ["cancel", "pause", "resume", "clone"].map((name) =>
    h("button", { type: "button", id: `job-${name}`, onclick: act(name) }, name[0].toUpperCase() + name.slice(1)));
  const history = h("ol", { id: "job-history", class: "history" });
  const log = h("ol", { id: "job-log", class: "log" });
  const checkpoints = h("tbody", { id: "job-checkpoints" });
  const charts = h("div", { class: "charts" });
  const policy = h("div", { id: "policy" });

  function render(current) {
    job = current;
    statusEl.replaceChildren(statusBadge(job.status, "job-status"));
    progress.value = job.progress.fraction || 0;
    eta.textContent = job.progress.eta_seconds ? `ETA ${Math.round(job.progress.eta_seconds)} s` : "";
    // Why a queued job waits (what no node has room for now), or that a running one's worker is gone.
    waiting.textContent = job.status === "queued" && job.queued_reason ? `Waiting: ${job.queued_reason}`
      : job.status === "running" && job.stale_since ? `Its worker stopped renewing its lease at ${
        new Date(job.stale_since).toLocaleTimeString()}; the job goes back to the queue when the lease ends.` : "";
    const finished = TERMINAL.has(job.status);
    buttons[0].disabled = finished;
    buttons[1].disabled = job.status !== "running" && job.status !== "queued";
    buttons[2].disabled = job.status !== "paused";
  }

  show(h("section", { class: "job" },
    h("h1", {}, job.name || job.id, " ", statusEl),
    h("p", { class: "hint", id: "job-summary" }, `${job.agent} on ${job.env}, seed ${job.seed}; `,
      `${job.resources.num_cpus} CPU${job.resources.num_cpus === 1 ? "" : "s"}`,
      job.resources.num_gpus ? `, ${job.resources.num_gpus} GPU` : "", `, device ${job.device}`,
      job.manifest && job.manifest.device ? ` (trained on ${job.manifest.device})` : "",
      job.group_id ? h("span", {}, ", group ", h("a", { href: `#/groups/${job.group_id}` }, job.group_id)) : ""),
    h("div", { class: "progress-line" }, progress, eta), waiting,
    h("div", { class: "actions" }, buttons), message,
    charts, policy,
    h("h2", {}, "Checkpoints"),
    h("div", { class: "table-wrap" }, h("table", {}, h("thead", {}, h("tr", {},
      ["Kind", "Timestep", "Eval return", "Size", ""].map((t) => h("th", { scope: "col" }, t)))), checkpoints)),
    h("div", { class: "columns" },
      h("div", {}, h("h2", {}, "Status history"), history),
      h("div", {}, h("h2", {}, "Log"), log)),
    h("h2", {}, "Spec and manifest"),
    h("pre", { id: "job-spec" }, JSON.stringify({ spec: withoutVolatile(job), manifest: job.manifest }, null, 2))));
  render(job);

  const returnChart = lineChart(charts, { id: "chart-return", title: "Episode return", smoothing: true });
  const evalChart = lineChart(charts, { id: "chart-eval", title: "Evaluation return (mean ± std)", band: true });
  const trainCharts = new Map();
  leave.push(() => [returnChart, evalChart, ...trainCharts.values()].forEach((c) => c.destroy()));

  const seriesOf = (kind, metric) => api.get(`/jobs/${jobId}/series`, { kind, metric, max_points: 2000 });
  // Each chart holds what its series read held (up to its last_seq); the socket follows from the oldest
  // of those, and each chart takes only the points newer than its own read.
  const readUpTo = new Map();
  const trainChart = (name, upTo) => { // one training statistic's chart, holding what came up to `upTo`
    const chart = lineChart(charts, { id: `chart-${name}`, title: name });
    readUpTo.set(chart, upTo);
    trainCharts.set(name, chart);
    return chart;
  };
  try {
    const [returns, evalMean, evalStd, firstTrain] = await Promise.all([
      seriesOf("episode", "return"), seriesOf("eval", "eval_return_mean"), seriesOf("eval", "eval_return_std"),
      api.get(`/jobs/${jobId}/metrics`, { kind: "train", limit: 1 })]);
    returnChart.load(returns);
    readUpTo.set(returnChart, returns.last_seq);
    evalChart.load(evalMean, evalStd);
    readUpTo.set(evalChart, Math.min(evalMean.last_seq, evalStd.last_seq));
    const names = firstTrain.data.length ? Object.keys(firstTrain.data[0].values) : [];
    for (const name of TRAIN_METRICS.filter((n) => names.includes(n))) {
      const series = await seriesOf("train", name);
      trainChart(name, series.last_seq).load(series);
    }
  } catch (error) {
    charts.append(problem(error));
  }
  let lastSeq = readUpTo.size ? Math.min(...readUpTo.values()) : 0;
  const seen = new Set(); // status and log events already listed

  // The stored status changes and log lines (the charts have their points already), oldest first: every
  // status change, and the newest LOG_LINES log lines (a note says when older ones are left out).
  const stored = await Promise.all([storedEvents("status", Infinity), storedEvents("log", LOG_LINES)]);
  for (const event of stored.flat().sort((a, b) => a.seq - b.seq)) addEvent(event);
  if (stored[1].skipped) {
    log.before(h("p", { id: "job-log-skipped", class: "hint" },
      `${stored[1].skipped} older log lines are not shown (GET /api/v1/jobs/${jobId}/events?type=log has them).`));
  }

  // Every stored event of one type, page by page; past `keep`, only the newest `keep` (and how many not).
  async function storedEvents(type, keep) {
    let events = [];
    let skipped = 0;
    for (let after = 0; after !== null;) {
      const page = await api.get(`/jobs/${jobId}/events`, { after, limit: 5000, type }).catch(() => null);
      if (!page) break;
      events.push(...page.data);
      if (events.length > keep) {
        skipped += events.length - keep;
        events = events.slice(-keep);
      }
      after = page.next_after;
    }
    events.skipped = skipped;
    return events;
  }
  loadCheckpoints().then((count) => count && loadPolicy()); // a job without a checkpoint has no policy yet

  function addEvent(event) {
    if (event.type === "status" || event.type === "log") {
      if (seen.has(event.seq)) return;
      seen.add(event.seq);
    }
    if (event.type === "status") {
      const d = event.data;
      history.append(h("li", {}, `${new Date(event.time).toLocaleTimeString()} ${d.status}`,
        d.error ? ` (${d.error.code}: ${d.error.message})` : ""));
    } else if (event.type === "log") {
      log.append(h("li", { class: `log-${event.data.level}` }, `${event.data.level}: ${event.data.message}`));
    } else if (event.type === "metric") {
      const m = event.data;
      const fresh = (chart) => { // newer than what the chart holds (each point once, in seq order)
        if (!(event.seq > (readUpTo.get(chart) ?? Infinity))) return false;
        readUpTo.set(chart, event.seq);
        return true;
      };
      if (m.kind === "episode" && "return" in m.values && fresh(returnChart)) {
        returnChart.append(m.timestep, m.values.return);
      } else if (m.kind === "eval" && fresh(evalChart)) {
        evalChart.append(m.timestep, m.values.eval_return_mean, m.values.eval_return_std);
      } else if (m.kind === "train") {
        if (!trainCharts.size) { // the job's first training statistics, arrived live: their charts start now
          for (const name of TRAIN_METRICS.filter((n) => n in m.values)) trainChart(name, event.seq - 1);
        }
        for (const [name, chart] of trainCharts) {
          if (name in m.values && fresh(chart)) chart.append(m.timestep, m.values[name]);
        }
      }
    } else if (event.type === "checkpoint") {
      loadCheckpoints();
      loadPolicy();
    }
  }

  async function loadCheckpoints() { // returns how many there are
    const list = await api.get(`/jobs/${jobId}/checkpoints`).catch(() => ({ data: [] }));
    checkpoints.replaceChildren(...list.data.map((c) => h("tr", {},
      h("td", {}, c.kind), h("td", { class: "num" }, c.timestep), h("td", { class: "num" }, number(c.eval_return)),
      h("td", { class: "num" }, `${Math.round((c.size_bytes || 0) / 1024)} KiB`),
      h("td", {}, h("button", { type: "button", onclick: () => api.download(
        `/jobs/${jobId}/checkpoints/${c.id}/download`, `${jobId}-${c.id}.safetensors`).catch((e) => {
        message.textContent = e.message;
      }) }, "Download")))));
    return list.data.length;
  }

  async function loadPolicy() {
    if (job.env !== "GridWorld-v0") return;
    try {
      const table = await api.get(`/jobs/${jobId}/policy`);
      policy.replaceChildren(h("h2", {}, "Greedy policy"), gridworldPolicy(table, job.env_kwargs.size || 4));
    } catch (error) {
      if (error.status !== 409 && error.status !== 404) policy.replaceChildren(problem(error));
    }
  }

  let closeSocket = null;
  let stopped = false;
  const follow = () => {
    closeSocket = api.followEvents(jobId, lastSeq, (event) => {
      lastSeq = Math.max(lastSeq, event.seq);
      addEvent(event);
      if (event.type === "status") api.get(`/jobs/${jobId}`).then(render).catch(() => {});
    }, () => {
      if (!stopped && !TERMINAL.has(job.status)) setTimeout(follow, 1000); // reconnect after a drop
    });
  };
  follow();
  const timer = setInterval(() => {
    if (!TERMINAL.has(job.status)) api.get(`/jobs/${jobId}`).then(render).catch(() => {});
  }, 2000);
  leave.push(() => { stopped = true; clearInterval(timer); if (closeSocket) closeSocket(); });
}

function withoutVolatile(job) {
  const { progress, result, status, started_at, finished_at, attempts, stale_since, last_resume, manifest, error,
          ...spec } = job;
  return spec;
}

function gridworldPolicy(table, size) {
  const best = table.q_values.map((row) => Math.max(...row));
  const low = Math.min(...best);
  const high = Math.max(...best);
  const grid = h("div", { id: "policy-grid", class: "grid", role: "grid", "aria-label": "Greedy action per cell" });
  grid.style.gridTemplateColumns = `repeat(${size}, 1fr)`;
  for (let r = 0; r < size; r++) {
    for (let c = 0; c < size; c++) {
      const state = r * size + c;
      const goal = r === size - 1 && c === size - 1;
      const action = table.greedy_actions[state];
      const cell = h("div", { class: goal ? "cell goal" : "cell", role: "gridcell",
                              dataset: { state, action: goal ? "goal" : action },
                              title: `state ${state}: max Q ${number(best[state], 3)}` },
        goal ? "★" : ACTION_ARROWS[action]);
      const heat = high > low ? (best[state] - low) / (high - low) : 0.5;
      cell.style.setProperty("--heat", heat.toFixed(3));
      grid.append(cell);
    }
  }
  return grid;
}

// Submit: a form generated from the catalogue; the server's 422 messages shown beside their fields.

async function submitPage() {
  let agents;
  let envs;
  try {
    [agents, envs] = await Promise.all([api.get("/agents"), api.get("/envs")]);
  } catch (error) {
    show(h("section", {}, h("h1", {}, "Submit a job"), problem(error)));
    return;
  }
  const agentSelect = h("select", { id: "submit-agent", name: "agent" },
    agents.map((a) => h("option", { value: a.name }, a.name)));
  const envSelect = h("select", { id: "submit-env", name: "env" });
  const fields = h("fieldset", { id: "submit-hyperparameters" }, h("legend", {}, "Hyperparameters"));
  const envFields = h("fieldset", { id: "submit-env-kwargs" }, h("legend", {}, "Environment options"));
  const general = h("p", { id: "submit-error", class: "error", role: "alert" });
  const budget = h("input", { id: "submit-total_timesteps", name: "total_timesteps", type: "number", min: 1,
                              value: 20000 });
  const seed = h("input", { id: "submit-seed", name: "seed", type: "number", min: 0, placeholder: "random" });
  const errorSlot = (name) => h("span", { class: "field-error", dataset: { field: name }, role: "alert" });

  function fillEnvs() {
    const agent = agents.find((a) => a.name === agentSelect.value);
    envSelect.replaceChildren(...envs.filter((e) => e.agents.includes(agent.name)).map((e) =>
      h("option", { value: e.id }, e.id)));
    const props = agent.hyperparameters_schema.properties || {};
    fields.replaceChildren(h("legend", {}, "Hyperparameters (empty: the agent's default for the env)"),
      ...Object.entries(props).map(([name, schema]) => schemaField("hp", "hyperparameters", name, schema,
        agent.defaults[name] ?? schema.default)));
    fillEnvKwargs();
  }

  function fillEnvKwargs() {
    const env = envs.find((e) => e.id === envSelect.value);
    const props = (env && env.env_kwargs_schema.properties) || {};
    envFields.hidden = !Object.keys(props).length;
    envFields.replaceChildren(h("legend", {}, "Environment options (empty: the default)"),
      ...Object.entries(props).map(([name, schema]) => schemaField("envkw", "env_kwargs", name, schema, schema.default)));
  }

  // One input for a JSON-schema property: a select for enums and booleans, text for numbers and the rest
  // (the server checks the value and its 422 names the field).
  function schemaField(prefix, group, name, schema, fallback) {
    const kind = schema.type || (schema.anyOf || []).map((t) => t.type).find((t) => t && t !== "null");
    const attrs = { id: `${prefix}-${name}`, name, title: schema.description || name, dataset: { kind, group },
                    placeholder: fallback === undefined ? "" : JSON.stringify(fallback) };
    let input;
    if (schema.enum) {
      input = h("select", attrs, h("option", { value: "" }, "default"), schema.enum.map((v) => h("option", { value: v }, v)));
    } else if (kind === "boolean") {
      input = h("select", attrs, ["", "true", "false"].map((v) => h("option", { value: v }, v || "default")));
    } else {
      input = h("input", { ...attrs, type: "text", inputmode: kind === "integer" || kind === "number" ? "decimal" : "text" });
    }
    const low = schema.minimum ?? (schema.exclusiveMinimum !== undefined ? `>${schema.exclusiveMinimum}` : undefined);
    const high = schema.maximum ?? (schema.exclusiveMaximum !== undefined ? `<${schema.exclusiveMaximum}` : undefined);
    const bounds = low !== undefined || high !== undefined ? ` [${low ?? "…"}, ${high ?? "…"}]` : "";
    return h("div", { class: "field" }, h("label", { for: attrs.id }, name, h("small", {}, bounds)), input,
      h("small", { class: "hint" }, schema.description || ""), errorSlot(`${group}.${name}`));
  }
  agentSelect.addEventListener("change", fillEnvs);
  envSelect.addEventListener("change", fillEnvKwargs);

  const form = h("form", { id: "submit-form", class: "card", onsubmit: async (event) => {
    event.preventDefault();
    general.textContent = "";
    form.querySelectorAll(".field-error").forEach((slot) => { slot.textContent = ""; });
    const values = { hyperparameters: {}, env_kwargs: {} };
    for (const input of [...fields.querySelectorAll("[data-group]"), ...envFields.querySelectorAll("[data-group]")]) {
      if (input.value === "") continue;
      const kind = input.dataset.kind;
      let value = input.value;
      if (kind === "boolean") value = value === "true";
      else if (kind !== "string" || value.startsWith("[") || value.startsWith("{")) {
        try {
          value = JSON.parse(value);
        } catch {
          // sent as typed: the server's 422 names what is wrong with it
        }
      }
      values[input.dataset.group][input.name] = value;
    }
    const body = { agent: agentSelect.value, env: envSelect.value, ...values };
    if (budget.value) body.total_timesteps = Number(budget.value);
    if (seed.value) body.seed = Number(seed.value);
    try {
      const job = await api.post("/jobs", body);
      location.hash = `#/jobs/${job.id}`;
    } catch (error) {
      let placed = false;
      for (const item of (error.status === 422 && Array.isArray(error.detail) ? error.detail : [])) {
        const slot = form.querySelector(`.field-error[data-field="${(item.loc || []).join(".")}"]`);
        if (slot) {
          slot.textContent = item.msg;
          placed = true;
        }
      }
      general.textContent = placed ? "Fix the fields marked below." : error.message;
    }
  } },
    h("h1", {}, "Submit a job"),
    h("div", { class: "field" }, h("label", { for: "submit-agent" }, "Agent"), agentSelect, errorSlot("agent")),
    h("div", { class: "field" }, h("label", { for: "submit-env" }, "Environment"), envSelect, errorSlot("env")),
    h("div", { class: "field" }, h("label", { for: "submit-total_timesteps" }, "Total timesteps"), budget,
      errorSlot("total_timesteps")),
    h("div", { class: "field" }, h("label", { for: "submit-seed" }, "Seed"), seed, errorSlot("seed")),
    envFields, fields, general, h("button", { type: "submit", id: "submit-button" }, "Submit"));
  show(form);
  fillEnvs();
}

// Routing.

async function route() {
  leave.forEach((stop) => stop());
  leave = [];
  try {
    if (!(await signedIn())) return;
  } catch (error) {
    show(problem(error));
    return;
  }
  const [path, search] = (location.hash.slice(1) || "/jobs").split("?");
  const query = new URLSearchParams(search || "");
  const match = path.match(/^\/(jobs|groups|sweeps)\/([\w-]+)$/);
  try {
    if (match && match[1] === "jobs") await jobPage(match[2]);
    else if (match && match[1] === "groups") await groupPage(h, show, leave, match[2], query);
    else if (match && match[1] === "sweeps") await sweepPage(h, show, leave, match[2]);
    else if (path === "/groups" || path === "/sweeps") await listPage(h, show, path.slice(1));
    else if (path === "/compare") await comparePage(h, show, leave, query);
    else if (path === "/submit") await submitPage();
    else jobsPage(query);
  } catch (error) {
    show(h("section", {}, problem(error)));
  }
  app.focus({ preventScroll: true });
}

window.addEventListener("hashchange", route);
route();
