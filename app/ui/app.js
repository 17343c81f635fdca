// IRC Lab Service: the results page. Plain ES module, no framework, no build step.
//
// The lab's API key lives in sessionStorage (this tab only, never in the URL) and goes out in the
// X-API-Key header of every fetch() to the JSON API. Views are picked by the URL fragment:
//   #/datasets (default)   datasets with their fits, upload, start a fit with default options
//   #/fits                 every fit with its status
//   #/fits/<id>            one fit: progress polled every second while queued or running, then
//                          the estimates, warnings and the report's figures
// Everything shown is built with DOM calls and textContent (nothing from the API becomes markup),
// and images the API serves behind the key are fetched with it and shown from blob: URLs.

const KEY = "irc.apiKey";
const POLL_MS = 1000;
const LIST_REFRESH_MS = 2000;
const ACTIVE = new Set(["queued", "running"]);
const FIGURE_TITLES = {
  estimates: "Estimates with 90 % intervals against the prior box",
  convergence: "EM convergence",
  surface: "Log-likelihood surface with the EM path",
  examples: "Example trials: recorded and believed paths",
  ppc: "Posterior predictive check",
  identifiability: "Correlation of the estimates",
  model_check: "Between networks and goodness of fit",
};

const main = document.getElementById("main");
const nav = document.getElementById("nav");

// ---------------------------------------------------------------- small helpers

/** h("a", {href: "#/x", class: "c"}, "text", child) → an element; strings become text nodes. */
function h(tag, props = {}, ...children) {
  const el = document.createElement(tag);
  for (const [name, value] of Object.entries(props)) {
    if (value === undefined || value === null || value === false) continue;
    if (name === "class") el.className = value;
    else if (name === "dataset") Object.assign(el.dataset, value);
    else if (name.startsWith("on")) el.addEventListener(name.slice(2), value);
    else if (name in el && typeof value !== "string") el[name] = value;
    else el.setAttribute(name, value === true ? "" : value);
  }
  for (const child of children.flat()) {
    if (child === undefined || child === null || child === false) continue;
    el.append(child instanceof Node ? child : String(child));
  }
  return el;
}

function fmt(value, digits = 4) {
  if (value === null || value === undefined) return "–";
  if (typeof value !== "number") return String(value);
  if (!Number.isFinite(value)) return String(value);
  if (value !== 0 && (Math.abs(value) >= 1e5 || Math.abs(value) < 1e-3)) return value.toExponential(digits - 1);
  return String(Number(value.toPrecision(digits)));
}

function when(iso) {
  if (!iso) return "–";
  // The API's timestamps are UTC; one without an offset is read as UTC too.
  const date = new Date(/[zZ]|[+-]\d\d:?\d\d$/.test(iso) ? iso : iso + "Z");
  if (Number.isNaN(date.getTime())) return iso;
  return date.toLocaleString(undefined, { dateStyle: "medium", timeStyle: "medium" });
}

const short = (id) => (id || "").slice(0, 8);
const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

function badge(status) {
  return h("span", { class: `badge badge-${status}`, dataset: { status } }, status);
}

function table(caption, headers, rows, props = {}) {
  return h("div", { class: "table-wrap" },
    h("table", props,
      caption ? h("caption", {}, caption) : null,
      h("thead", {}, h("tr", {}, headers.map((x) => h("th", { scope: "col" }, x)))),
      h("tbody", {}, rows)));
}

function notice(kind, ...text) {
  return h("p", { class: `notice ${kind}`, role: kind === "error" ? "alert" : "status" }, ...text);
}

// ---------------------------------------------------------------- the API

class ApiError extends Error {
  constructor(status, problem) {
    super(problem.detail || problem.title || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
  }
}

const getKey = () => sessionStorage.getItem(KEY);

async function api(path, { method = "GET", body, as = "json", headers = {} } = {}) {
  for (let attempt = 0; ; attempt++) {
    const response = await fetch(path, {
      method, body, cache: "no-store", credentials: "omit", redirect: "error",
      headers: { "X-API-Key": getKey() || "", ...headers },
    });
    if (response.status === 429 && attempt < 3) {  // over the rate limit: wait as told, then retry
      await sleep(1000 * Math.min(30, Number(response.headers.get("Retry-After")) || 1));
      continue;
    }
    if (response.status === 401) {
      signOut("The service did not accept this key; enter it again.");
      throw new ApiError(401, { title: "Unauthorized" });
    }
    if (!response.ok) {
      const problem = await response.json().catch(() => ({}));
      throw new ApiError(response.status, problem);
    }
    if (as === "blob") return response.blob();
    if (as === "text") return response.text();
    return response.json();
  }
}

const ensembles = new Map();  // "name:version" → {name: {unit, description}}

async function thetaInfo(ensemble) {
  const id = `${ensemble.name}:${ensemble.version}`;
  if (!ensembles.has(id)) {
    const info = api(`/v1/ensembles/${encodeURIComponent(ensemble.name)}/versions/${Number(ensemble.version)}`)
      .then((v) => Object.fromEntries(((v.manifest || {}).task?.theta || []).map((c) => [c.name, c])))
      .catch(() => ({}));
    ensembles.set(id, info);
  }
  return ensembles.get(id);
}

// ---------------------------------------------------------------- views and routing

let generation = 0;       // each view gets a number; timers of an older view stop themselves
let blobUrls = [];        // revoked when the view changes

function blobUrl(blob) {
  const url = URL.createObjectURL(blob);
  blobUrls.push(url);
  return url;
}

function show(title, ...children) {
  document.title = `${title} · IRC Lab Service`;
  main.replaceChildren(...children);
  for (const link of nav.querySelectorAll("a[data-nav]")) {
    const current = location.hash.startsWith(`#/${link.dataset.nav}`);
    if (current) link.setAttribute("aria-current", "page"); else link.removeAttribute("aria-current");
  }
  const heading = main.querySelector("h1");
  if (heading && document.activeElement === document.body) {
    heading.tabIndex = -1;
    heading.focus({ preventScroll: true });
  }
}

function route() {
  const mine = ++generation;
  for (const url of blobUrls) URL.revokeObjectURL(url);
  blobUrls = [];
  if (!getKey()) {
    nav.hidden = true;
    return keyView();
  }
  nav.hidden = false;
  const hash = location.hash;
  const fit = hash.match(/^#\/fits\/([0-9a-f]{32})$/);
  const view = fit ? fitView(fit[1], mine) : hash === "#/fits" ? fitsView(mine) : datasetsView(mine);
  view.catch((e) => {
    if (mine === generation && !(e instanceof ApiError && e.status === 401)) {
      show("Error", h("h1", {}, "Something went wrong"), notice("error", e.message));
    }
  });
}

function signOut(message) {
  sessionStorage.removeItem(KEY);
  keyMessage = message || "";
  route();
}

// ---------------------------------------------------------------- key entry

let keyMessage = "";

function keyView() {
  const error = h("div", { id: "key-error" }, keyMessage ? notice("error", keyMessage) : null);
  keyMessage = "";
  const input = h("input", {
    id: "api-key", name: "api-key", type: "password", required: true, autocomplete: "off",
    spellcheck: "false", "aria-describedby": "key-help", placeholder: "irc_…",
  });
  const submit = h("button", { type: "submit", class: "primary" }, "Show my lab's results");
  const form = h("form", { id: "key-form", class: "card narrow", onsubmit: async (event) => {
    event.preventDefault();
    const key = input.value.trim();
    if (!key) return;
    submit.disabled = true;
    error.replaceChildren();
    try {
      const response = await fetch("/v1/datasets?limit=1", { headers: { "X-API-Key": key }, cache: "no-store" });
      if (response.status === 401) throw new Error("The service did not accept this key.");
      if (!response.ok) throw new Error(`The service answered ${response.status}; try again.`);
      sessionStorage.setItem(KEY, key);
      if (!location.hash.startsWith("#/")) history.replaceState(null, "", "#/datasets");
      route();
    } catch (e) {
      error.replaceChildren(notice("error", e.message));
      submit.disabled = false;
      input.focus();
    }
  } },
  h("h1", {}, "Your lab's fits"),
  h("p", {}, "Enter your lab's API key to see its datasets, follow running fits and read their reports."),
  h("label", { for: "api-key" }, "API key"),
  input,
  h("p", { id: "key-help", class: "help" },
    "The key printed by ", h("code", {}, "irc keys create"), ". It is kept in this browser tab only ",
    "(session storage) and sent in the X-API-Key header; closing the tab forgets it."),
  error,
  submit);
  show("Sign in", form);
  input.focus();
}

// ---------------------------------------------------------------- datasets

async function loadAll(path) {
  const items = [];
  for (let offset = 0; offset < 1000; offset += 200) {
    const page = await api(`${path}${path.includes("?") ? "&" : "?"}limit=200&offset=${offset}`);
    items.push(...page.items);
    if (items.length >= page.total || page.items.length === 0) break;
  }
  return items;
}

function fitLink(fit) {
  const progress = fit.progress || {};
  const step = Number.isInteger(progress.step) && Number.isInteger(progress.steps)
    ? ` · ${PHASES[progress.phase] || progress.phase} ${progress.step}/${progress.steps}` : "";
  const iteration = fit.status === "running" ? step : fit.report === "pending" ? " · report being built…" : "";
  return h("a", { href: `#/fits/${fit.id}`, class: "fit-link", "aria-label": `fit ${short(fit.id)}, ${fit.status}` },
    badge(fit.status), h("span", { class: "mono" }, short(fit.id)), iteration);
}

async function datasetsView(mine) {
  const status = h("div", { "aria-live": "polite" });
  const region = h("div", { id: "datasets" }, h("p", { class: "muted" }, "Loading datasets…"));
  show("Datasets",
    h("div", { class: "title-row" }, h("h1", {}, "Datasets")),
    uploadForm(status, () => refresh()),
    status,
    region);

  let shown = null;
  async function refresh() {
    const [datasets, fits] = await Promise.all([loadAll("/v1/datasets"), loadAll("/v1/fits")]);
    if (mine !== generation) return false;
    const active = fits.some((f) => ACTIVE.has(f.status) || f.report === "pending");
    // Re-render only on a change, so a refresh does not take the keyboard focus away for nothing.
    const signature = JSON.stringify([datasets.map((d) => d.id), fits.map((f) => [f.id, f.status, f.progress?.iteration])]);
    if (signature === shown) return active;
    shown = signature;
    const byDataset = new Map();
    for (const fit of fits) {
      if (!byDataset.has(fit.dataset)) byDataset.set(fit.dataset, []);
      byDataset.get(fit.dataset).push(fit);
    }
    if (datasets.length === 0) {
      region.replaceChildren(notice("info", "No datasets yet: upload trials above, or with the API (POST /v1/datasets)."));
    } else {
      region.replaceChildren(table(`${datasets.length} dataset${datasets.length === 1 ? "" : "s"}, newest first`,
        ["Name", "Trials", "Steps", "Created", "Fits", h("span", { class: "sr-only" }, "Actions")],
        datasets.map((d) => h("tr", { dataset: { dataset: d.id } },
          h("th", { scope: "row" }, d.name || d.filename || "untitled",
            h("div", { class: "muted mono small" }, short(d.id), d.filename && d.name ? ` · ${d.filename}` : "")),
          h("td", { class: "num" }, d.n_trials),
          h("td", { class: "num" }, d.n_steps),
          h("td", {}, when(d.created_at)),
          h("td", {}, (byDataset.get(d.id) || []).length
            ? h("ul", { class: "fit-list" }, byDataset.get(d.id).map((f) => h("li", {}, fitLink(f))))
            : h("span", { class: "muted" }, "none")),
          h("td", {}, startFitButton(d, status)))),
        { id: "datasets-table" }));
    }
    return active;
  }

  await refreshLoop(mine, refresh);
}

/** Run `refresh` now and again every LIST_REFRESH_MS while it says some fit is still active. */
async function refreshLoop(mine, refresh) {
  while (mine === generation) {
    let active;
    try {
      active = await refresh();
    } catch (e) {
      if (mine !== generation || (e instanceof ApiError && e.status === 401)) return;
      throw e;
    }
    if (!active) return;
    await sleep(LIST_REFRESH_MS);
  }
}

function uploadForm(status, done) {
  const file = h("input", { id: "upload-file", name: "file", type: "file", required: true,
                            accept: ".csv,.parquet,.json,text/csv,application/json" });
  const name = h("input", { id: "upload-name", name: "name", type: "text", maxlength: "200", autocomplete: "off" });
  const unit = (id, label, options) => h("div", { class: "field" },
    h("label", { for: id }, label),
    h("select", { id, name: id }, options.map((o) => h("option", { value: o }, o))));
  const submit = h("button", { type: "submit", class: "primary" }, "Upload");
  const form = h("form", { id: "upload-form", class: "upload-grid", onsubmit: async (event) => {
    event.preventDefault();
    if (!file.files.length) return;
    const metadata = { length_unit: form.elements["upload-length"].value,
                       angle_unit: form.elements["upload-angle"].value,
                       time_unit: form.elements["upload-time"].value };
    if (name.value.trim()) metadata.name = name.value.trim();
    const body = new FormData();
    body.append("file", file.files[0]);
    body.append("metadata", JSON.stringify(metadata));
    submit.disabled = true;
    status.replaceChildren(notice("info", "Uploading and validating…"));
    try {
      const d = await api("/v1/datasets", { method: "POST", body });
      status.replaceChildren(notice("success", `Dataset “${d.name || d.filename || short(d.id)}”: ${d.n_trials} trials, `
        + `${d.n_steps} steps.`));
      form.reset();
      await done();
    } catch (e) {
      if (!(e instanceof ApiError && e.status === 401)) status.replaceChildren(notice("error", `Upload refused: ${e.message}`));
    } finally {
      submit.disabled = false;
    }
  } },
  h("div", { class: "field wide" }, h("label", { for: "upload-file" }, "Trials file (CSV, Parquet or JSON)"), file),
  h("div", { class: "field wide" }, h("label", { for: "upload-name" }, "Name (optional)"), name),
  unit("upload-length", "Length unit", ["m", "cm", "mm"]),
  unit("upload-angle", "Angle unit", ["rad", "deg"]),
  unit("upload-time", "Time unit", ["s", "ms"]),
  h("div", { class: "field actions" }, submit));
  return h("details", { class: "card" }, h("summary", {}, "Upload trials"),
    h("p", { class: "help" }, "One row per time step: trial, t, x, y, heading, v, w, action_v, action_w, target_x, target_y."),
    form);
}

function startFitButton(dataset, status) {
  const button = h("button", { type: "button", class: "secondary start-fit",
                               "aria-label": `Start a fit of ${dataset.name || short(dataset.id)} with default options`,
                               onclick: async () => {
    button.disabled = true;
    try {
      const fit = await api("/v1/fits", { method: "POST", headers: { "Content-Type": "application/json" },
                                          body: JSON.stringify({ dataset: dataset.id }) });
      location.hash = `#/fits/${fit.id}`;
    } catch (e) {
      if (!(e instanceof ApiError && e.status === 401)) status.replaceChildren(notice("error", `Fit refused: ${e.message}`));
      button.disabled = false;
    }
  } }, "Start fit");
  return button;
}

// ---------------------------------------------------------------- fits

// Each phase of a fit reports its own step and cap (worker/fit.py FitProgress).
const PHASES = { em: "EM", "sensory check": "Sensory check", scoring: "Scoring", intervals: "Intervals",
                 "goodness of fit": "Goodness of fit", bootstrap: "Bootstrap", report: "Report" };

/** "Scoring: step 3 of 20", or null for a progress without its phase's step and cap. */
function phaseStep(p) {
  if (!Number.isInteger(p.step) || !Number.isInteger(p.steps)) return null;
  const start = p.phase === "em" && Number.isInteger(p.start) && p.starts > 1 ? ` (start ${p.start + 1} of ${p.starts})` : "";
  return `${PHASES[p.phase] || p.phase || p.stage}${start}: step ${p.step} of ${p.steps}`;
}

function progressText(fit) {
  const p = fit.progress || {};
  if (fit.status === "queued") return "waiting for a worker";
  if (fit.status !== "running") return fit.status === "succeeded" && fit.result ? `${fit.result.iterations} EM iterations` : "";
  const step = phaseStep(p);
  if (step) {
    const what = {
      em: "searching for the basin by EM", "sensory check": "checking the other sensory hypotheses by EM",
      // The approach climbs on EM's subset of the trials first (models.inference Tuning.scoring_approach).
      scoring: `scoring to the maximum${p.approach ? ` (on EM's ${p.trials} trials first)` : ""}`,
      intervals: "the intervals at θ̂ (refining the estimate where their score says so)",
      "goodness of fit": "the goodness of fit (data simulated at θ̂)", bootstrap: "the parametric bootstrap",
      report: `building the report (${p.section})`,
    }[p.phase];
    return what ? `${what}; ${step}` : step;
  }
  // A progress written before the phases had their own counters.
  if (p.stage === "em") return `${p.phase || "em"} iteration ${p.iteration}`;
  if (p.stage === "bootstrap") return `bootstrap ${p.replicate} of ${p.of}`;
  if (p.stage === "report") return `building the report (${p.section})`;
  return "starting";
}

async function fitsView(mine) {
  const region = h("div", { id: "fits" }, h("p", { class: "muted" }, "Loading fits…"));
  show("Fits", h("h1", {}, "Fits"), region);
  await refreshLoop(mine, async () => {
    const [fits, datasets] = await Promise.all([loadAll("/v1/fits"), loadAll("/v1/datasets")]);
    if (mine !== generation) return false;
    const names = new Map(datasets.map((d) => [d.id, d.name || d.filename || short(d.id)]));
    region.replaceChildren(fits.length === 0
      ? notice("info", "No fits yet: start one from the datasets page.")
      : table(`${fits.length} fit${fits.length === 1 ? "" : "s"}, newest first`,
        ["Fit", "Dataset", "Status", "Progress", "Created", "Finished"],
        fits.map((f) => h("tr", { dataset: { fit: f.id } },
          h("th", { scope: "row" }, h("a", { href: `#/fits/${f.id}`, class: "mono" }, short(f.id))),
          h("td", {}, names.get(f.dataset) || short(f.dataset)),
          h("td", {}, badge(f.status)),
          h("td", {}, progressText(f)),
          h("td", {}, when(f.created_at)),
          h("td", {}, when(f.finished_at)))),
        { id: "fits-table" }));
    return fits.some((f) => ACTIVE.has(f.status) || f.report === "pending");
  });
}

// ---------------------------------------------------------------- one fit

async function fitView(id, mine) {
  const heading = h("h1", {}, "Fit ", h("span", { class: "mono" }, short(id)));
  const state = h("div", { id: "fit-state", class: "state-row" });
  const summary = h("p", { id: "fit-summary", class: "summary", "aria-live": "polite" });
  const meta = h("dl", { id: "fit-meta", class: "meta" });
  const progress = h("section", { id: "fit-progress", class: "card", "aria-labelledby": "progress-h" });
  const outcome = h("div", { id: "fit-outcome" });
  const root = h("article", { id: "fit", dataset: { fit: id } },
    h("p", { class: "crumbs" }, h("a", { href: "#/fits" }, "← All fits")),
    heading, state, summary, meta, progress, outcome);
  show(`Fit ${short(id)}`, root);

  let datasetName = null;
  let shownFinal = null;  // the report state the outcome was rendered with
  let failures = 0;
  while (mine === generation) {
    let fit;
    try {
      fit = await api(`/v1/fits/${id}`);
      failures = 0;
    } catch (e) {
      if (mine !== generation || (e instanceof ApiError && e.status < 500)) throw e;
      failures += 1;  // the service is restarting, or the network blinked: keep trying, slower
      summary.textContent = `Cannot reach the service (${e.message}); retrying…`;
      await sleep(Math.min(10000, POLL_MS * 2 ** failures));
      continue;
    }
    if (mine !== generation) return;
    if (datasetName === null && fit.dataset) {
      datasetName = await api(`/v1/datasets/${fit.dataset}`).then((d) => d.name || d.filename || short(d.id))
        .catch(() => short(fit.dataset));
    }
    const info = await thetaInfo(fit.ensemble);
    if (mine !== generation) return;
    root.dataset.status = fit.status;
    renderState(fit, state, summary, mine);
    renderMeta(fit, meta, datasetName);
    renderProgress(fit, progress, info);
    progress.hidden = fit.status === "succeeded";  // the estimates below say it all
    if (!ACTIVE.has(fit.status)) {
      // A succeeded fit's report is built after it: "being built…" until it is ready or failed.
      const report = fit.report || "none";
      if (shownFinal !== report) {
        shownFinal = report;
        await renderOutcome(fit, outcome, info, mine);
      } else if (report === "pending") {
        renderReportPending(fit);
      }
      if (report !== "pending") return;
    }
    await sleep(POLL_MS);
  }
}

function renderState(fit, state, summary, mine) {
  const children = [badge(fit.status)];
  if (fit.attempts > 1) children.push(h("span", { class: "muted" }, `attempt ${fit.attempts}`));
  if (ACTIVE.has(fit.status)) {
    const cancel = h("button", { type: "button", class: "secondary", id: "cancel-fit",
                                 disabled: fit.cancel_requested, onclick: async () => {
      cancel.disabled = true;
      try {
        await api(`/v1/fits/${fit.id}/cancel`, { method: "POST" });
      } catch (e) {
        if (mine === generation) summary.textContent = `Cancel refused: ${e.message}`;
      }
    } }, fit.cancel_requested ? "Cancelling…" : "Cancel fit");
    children.push(cancel);
  }
  state.replaceChildren(...children);
  const text = { queued: "Queued: waiting for a worker.", running: `Running: ${progressText(fit)}.`,
                 succeeded: fit.report === "pending" ? "Succeeded; its report is being built." : "Succeeded.", failed: "Failed.", cancelled: "Cancelled." }[fit.status] || fit.status;
  if (summary.textContent !== text) summary.textContent = text;
}

function renderMeta(fit, meta, datasetName) {
  const o = fit.options || {};
  const row = (term, ...value) => [h("dt", {}, term), h("dd", {}, ...value)];
  meta.replaceChildren(
    ...row("Dataset", h("a", { href: "#/datasets" }, datasetName || short(fit.dataset))),
    ...row("Ensemble", `${fit.ensemble.name} v${fit.ensemble.version}`,
      fit.ensemble.ref ? h("span", { class: "muted" }, ` (${fit.ensemble.ref})`) : null),
    ...row("Options", `${o.particles} particles, up to ${o.max_iterations} EM iterations`
      + `${o.optimizer === "scoring" ? " then Fisher scoring" : o.optimizer ? ` (${o.optimizer})` : ""}`
      + `${o.starts > 1 ? `, ${o.starts} starts` : ""}${o.bootstrap ? `, ${o.bootstrap} bootstrap replicates` : ""}`),
    ...row("Created", when(fit.created_at)),
    ...row("Started", when(fit.started_at)),
    ...row("Finished", when(fit.finished_at)));
}

function renderProgress(fit, section, info) {
  const p = fit.progress || {};
  const children = [h("h2", { id: "progress-h" }, ACTIVE.has(fit.status) ? "Progress" : "Last progress")];
  if (!fit.progress) {
    children.push(h("p", { class: "muted" }, fit.status === "queued" ? "Waiting for a worker to pick the fit up…" : "No progress recorded."));
    section.replaceChildren(...children);
    return;
  }
  const iteration = p.iteration || 0;  // the fit's iterations so far, every phase's
  // The phase's own step of its own cap (older progress: the iteration of EM's cap).
  const hasStep = Number.isInteger(p.step) && Number.isInteger(p.steps);
  const step = hasStep ? p.step : iteration;
  const max = hasStep ? p.steps : p.max_iterations || fit.options?.max_iterations || 0;
  const start = p.phase === "em" && Number.isInteger(p.start) && p.starts > 1 ? ` (start ${p.start + 1} of ${p.starts})` : "";
  children.push(
    h("div", { class: "progress-line" },
      h("label", { for: "em-progress" }, `${PHASES[p.phase] || p.phase || "EM"}${start}: step `,
        h("strong", { id: "fit-step" }, String(step)), ` of ${max}`,
        h("span", { class: "muted" }, " · iteration ", h("span", { id: "fit-iteration" }, String(iteration)),
          " of the fit")),
      h("progress", { id: "em-progress", max: String(max || 1), value: String(Math.min(step, max || 1)) })),
    h("dl", { class: "meta compact" },
      h("dt", {}, "Stage"), h("dd", { id: "fit-stage" }, progressText(fit) || p.stage || "–"),
      h("dt", {}, "Log-likelihood"), h("dd", { id: "fit-loglik" }, fmt(p.log_likelihood, 6)),
      p.sigma_a !== undefined ? [h("dt", {}, "σ_a"), h("dd", {}, fmt(p.sigma_a))] : null));
  if (p.theta) {
    children.push(table(`Current θ (iteration ${iteration})`, ["Parameter", "Value", "Unit", "Meaning"],
      Object.entries(p.theta).map(([name, value]) => h("tr", {},
        h("th", { scope: "row", class: "mono" }, name),
        h("td", { class: "num" }, fmt(value)),
        h("td", {}, info[name]?.unit || ""),
        h("td", { class: "muted" }, info[name]?.description || ""))),
      { id: "theta-current", class: "params" }));
  }
  section.replaceChildren(...children);
}

async function renderOutcome(fit, outcome, info, mine) {
  if (fit.status === "failed") {
    outcome.replaceChildren(notice("error", "The fit failed: ", fit.error || "no reason recorded"));
    return;
  }
  if (fit.status === "cancelled") {
    outcome.replaceChildren(notice("info", "The fit was cancelled."));
    return;
  }
  const r = fit.result || {};
  const units = r.units || {};
  const fixed = r.fixed || {};
  const intervals = r.intervals_90 || {};
  // With an ensemble of several networks: the share of each interval's variance between them.
  const share = (r.between_network && r.between_network.share) || null;
  const percent = (v) => (typeof v === "number" && Number.isFinite(v) ? `${Math.round(100 * v)} %` : "–");
  const rows = Object.entries(r.estimates || {}).map(([name, value]) => {
    const interval = intervals[name];
    return h("tr", { dataset: { parameter: name } },
      h("th", { scope: "row", class: "mono" }, name),
      h("td", { class: "num" }, fmt(value)),
      h("td", { class: "num" }, name in fixed ? h("span", { class: "muted" }, "fixed")
        : interval ? `[${fmt(interval[0])}, ${fmt(interval[1])}]` : "–"),
      share ? h("td", { class: "num", dataset: { between: name } }, name in share ? percent(share[name]) : "–") : null,
      h("td", {}, units[name] || info[name]?.unit || ""),
      h("td", { class: "muted" }, info[name]?.description || ""));
  });
  const headers = ["Parameter", "θ̂", "90 % interval", ...(share ? ["Between networks"] : []), "Unit", "Meaning"];
  const stat = (term, value) => [h("dt", {}, term), h("dd", {}, value)];
  const motor = r.motor_noise || null;
  const gof = r.goodness_of_fit || {};
  const warnings = r.warnings || [];
  const report = r.report;
  const figures = h("div", { class: "figures", id: "figures" });
  const children = [
    h("section", { class: "card", "aria-labelledby": "estimates-h" },
      h("h2", { id: "estimates-h" }, "Estimates"),
      table("θ̂ with 90 % intervals (Laplace)" + (share ? `; the share of each interval's variance that lies `
        + `between the ensemble's ${r.between_network.members} networks` : ""), headers, rows,
        { id: "estimates", class: share ? "params with-between" : "params" }),
      h("dl", { class: "meta compact", id: "fit-stats" },
        ...stat("σ_a (motor noise)", fmt(r.sigma_a)),
        ...(motor ? stat("σ_v / σ_w (per channel)", `${fmt(motor.action_v)} / ${fmt(motor.action_w)}`) : []),
        ...stat("Log-likelihood", r.log_likelihood_se == null ? fmt(r.log_likelihood, 6)
          : `${fmt(r.log_likelihood, 6)} ± ${fmt(r.log_likelihood_se, 2)} (Monte Carlo)`),
        ...stat("AIC / BIC", `${fmt(r.aic, 6)} / ${fmt(r.bic, 6)}`),
        ...stat("EM iterations", `${r.iterations}${r.converged ? " (converged)" : " (not converged)"}`),
        ...stat("Trials", r.n_trials)),
      goodnessOfFit(gof)),
    h("section", { class: "card", "aria-labelledby": "warnings-h" },
      h("h2", { id: "warnings-h" }, "Warnings"),
      warnings.length
        ? h("ul", { class: "warnings", id: "warnings" }, warnings.map((w) => h("li", {}, w)))
        : h("p", { class: "muted", id: "warnings" }, "None.")),
  ];
  const state = fit.report || (report && report.figures ? "ready" : report && report.error ? "failed" : "skipped");
  if (state === "pending") {
    children.push(h("section", { class: "card", id: "report-section", "aria-labelledby": "report-h" },
      h("h2", { id: "report-h" }, "Report"),
      h("p", { class: "notice info", role: "status", id: "report-pending" }, reportPendingText(fit))));
  } else if (state === "failed") {
    children.push(notice("error", `The report could not be built: ${fit.report_error || (report && report.error)
      || "no reason recorded"}`));
  } else if (state === "ready" && report && report.figures) {
    const full = h("div", { id: "full-report" });
    const open = h("button", { type: "button", class: "secondary", id: "open-report",
                               onclick: () => showFullReport(fit.id, full, open, mine) }, "Show the full report");
    children.push(h("section", { class: "card", "aria-labelledby": "report-h" },
      h("div", { class: "title-row" }, h("h2", { id: "report-h" }, "Report"), open),
      figures, full));
  } else {
    children.push(notice("info", "No report for this fit (started with \"report\": false)."));
  }
  outcome.replaceChildren(...children);
  if (state !== "ready" || !report || !report.figures) return;
  await Promise.all(Object.entries(report.figures).map(async ([name, path]) => {
    const title = FIGURE_TITLES[name] || name;
    const img = h("img", { alt: title });
    const link = h("a", { class: "figure-link" }, img);
    const figure = h("figure", { class: "figure", dataset: { figure: name } }, link, h("figcaption", {}, title));
    figures.append(figure);
    try {
      const url = blobUrl(await api(path, { as: "blob" }));
      if (mine !== generation) return;
      img.src = url;
      link.href = url;
      link.target = "_blank";
      link.rel = "noopener";
      link.setAttribute("aria-label", `${title} (opens the image)`);
    } catch (e) {
      figure.replaceChildren(notice("error", `${title}: ${e.message}`));
    }
  }));
}

/** "Report being built…", with its section while the worker writes it. */
function reportPendingText(fit) {
  const p = fit.progress || {};
  return p.phase === "report" && p.section
    ? `Report being built… (${p.section}: step ${p.step} of ${p.steps})` : "Report being built…";
}

function renderReportPending(fit) {
  const pending = document.getElementById("report-pending");
  const text = reportPendingText(fit);
  if (pending && pending.textContent !== text) pending.textContent = text;
}

/** The goodness of fit (the data's log-likelihood against that of data simulated at θ̂ with the
 * same starts) and its worst trials, or nothing for a result without it. */
function goodnessOfFit(gof) {
  if (typeof gof.z !== "number") return null;
  const worst = gof.worst_trials || [];
  return h("div", { id: "goodness-of-fit", class: "gof" },
    h("p", {}, h("strong", {}, "Goodness of fit: "),
      `z = ${fmt(gof.z, 3)} (ln p̂ ${fmt(gof.log_likelihood, 6)} against ${fmt(gof.expected, 6)} ± ${fmt(gof.sd, 3)} `
      + `for data simulated at θ̂ with the same starts); ${gof.trials_below ?? 0} trials below −3 sd.`),
    worst.length
      ? table("The worst trials", ["Trial", "z", "Log-likelihood", "Rows"],
        worst.map((t) => h("tr", {},
          h("th", { scope: "row", class: "mono" }, String(t.trial)),
          h("td", { class: "num" }, fmt(t.z, 3)),
          h("td", { class: "num" }, fmt(t.log_likelihood, 5)),
          h("td", { class: "num" }, t.rows))),
        { id: "worst-trials" })
      : null);
}

/** The report's HTML in a sandboxed srcdoc frame (no scripts run there). The frame inherits this
 * page's policy, which refuses inline <style>: the report's stylesheet is lifted out and adopted
 * through the CSSOM instead. */
async function showFullReport(id, container, button, mine) {
  button.disabled = true;
  try {
    const html = await api(`/v1/fits/${id}/report`, { as: "text" });
    if (mine !== generation) return;
    // Lifted out of the text before parsing: even an inert parsed <style> counts against the policy.
    const styles = /<style\b[^>]*>([\s\S]*?)<\/style\s*>/gi;
    const css = [...html.matchAll(styles)].map((m) => m[1]).join("\n");
    const doc = new DOMParser().parseFromString(html.replace(styles, ""), "text/html");
    doc.querySelectorAll("script, link, meta[http-equiv], base").forEach((n) => n.remove());
    const frame = h("iframe", { id: "report-frame", title: "Full fit report", sandbox: "allow-same-origin",
                                referrerpolicy: "no-referrer" });
    frame.addEventListener("load", () => {
      const d = frame.contentDocument;
      if (!d) return;
      try {
        const sheet = new frame.contentWindow.CSSStyleSheet();
        sheet.replaceSync(css);
        d.adoptedStyleSheets = [sheet];
      } catch { /* unstyled, still readable */ }
      const fit = () => { frame.style.height = `${d.documentElement.scrollHeight + 8}px`; };
      fit();
      for (const img of d.images) img.addEventListener("load", fit);
    });
    frame.srcdoc = "<!DOCTYPE html>" + doc.documentElement.outerHTML;
    const download = h("a", { href: blobUrl(new Blob([html], { type: "text/html" })), download: `fit-${short(id)}-report.html` },
      "Download the report (HTML)");
    container.replaceChildren(h("p", {}, download), frame);
    button.textContent = "Full report below";
  } catch (e) {
    container.replaceChildren(notice("error", `The report could not be loaded: ${e.message}`));
    button.disabled = false;
  }
}

// ---------------------------------------------------------------- start

document.getElementById("sign-out").addEventListener("click", () => signOut());
window.addEventListener("hashchange", route);
route();
