// IRC Lab Service: the results page. Plain ES module, no framework, no build step.
//
// The lab's API key lives in sessionStorage (this tab only, never in the URL) and goes out in the
// X-API-Key header of every fetch() to the JSON API. Views are picked by the URL fragment:
//   #/datasets (default)   datasets with their fits, upload, start a fit with default options
//                          (or, for a dataset of several subjects, go to the group fit form)
//   #/fits                 every fit with its status
//   #/fits/<id>            one fit: progress polled every second while queued or running, then
//                          the estimates, warnings and the report's figures; once succeeded, a
//                          comparison with another fit of its dataset, recovery checks of its design
//                          and which trials to run next
//   #/group-fits           every group fit with its status and cells, and a form to start one
//                          (#/group-fits?dataset=<id>: the form opened on that dataset)
//   #/group-fits/<id>      one group fit: its cells' progress polled every second while queued or
//                          running (with a cancel button), then the population, the condition effects
//                          and the forest plot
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
      await sleep(retryAfterMs(response, 1000));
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
    if (as === "response") return response;  // the caller reads its status, headers and body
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
  const group = hash.match(/^#\/group-fits\/([0-9a-f]{32})$/);
  const groups = hash.match(/^#\/group-fits(?:\?dataset=([0-9a-f]{32}))?$/);  // ?dataset=: the form opened on it
  const view = fit ? fitView(fit[1], mine) : group ? groupFitView(group[1], mine)
    : hash === "#/fits" ? fitsView(mine) : groups ? groupFitsView(mine, groups[1]) : datasetsView(mine);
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
          h("td", {}, startFitButton(d, status), subjectsOf(d).length >= 2
            ? h("a", { href: `#/group-fits?dataset=${d.id}`, class: "group-fit-link",
                       "aria-label": `Set up a group fit of ${d.name || short(d.id)}` }, "Group fit…")
            : null))),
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

/** Poll a job (a fit, a group fit) at `path` every POLL_MS while this view is current; each answer
 * goes to `render(job, datasetName, info)` with its dataset's name and its ensemble's θ components,
 * which returns true once the job will not change any more. A 5xx or an unreachable service is
 * retried, slower each time, and said in `summary`; a 4xx is thrown to the view. */
async function followJob(path, mine, summary, render) {
  let datasetName = null;
  let failures = 0;
  while (mine === generation) {
    let job;
    try {
      job = await api(path);
      failures = 0;
    } catch (e) {
      if (mine !== generation || (e instanceof ApiError && e.status < 500)) throw e;
      failures += 1;  // the service is restarting, or the network blinked: keep trying, slower
      summary.textContent = `Cannot reach the service (${e.message}); retrying…`;
      await sleep(Math.min(10000, POLL_MS * 2 ** failures));
      continue;
    }
    if (mine !== generation) return;
    if (datasetName === null && job.dataset) {
      datasetName = await api(`/v1/datasets/${job.dataset}`).then((d) => d.name || d.filename || short(d.id))
        .catch(() => short(job.dataset));
    }
    const info = await thetaInfo(job.ensemble);
    if (mine !== generation) return;
    if (await render(job, datasetName, info)) return;
    await sleep(POLL_MS);
  }
}

async function fitView(id, mine) {
  const heading = h("h1", {}, "Fit ", h("span", { class: "mono" }, short(id)));
  const state = h("div", { id: "fit-state", class: "state-row" });
  const summary = h("p", { id: "fit-summary", class: "summary", "aria-live": "polite" });
  const meta = h("dl", { id: "fit-meta", class: "meta" });
  const progress = h("section", { id: "fit-progress", class: "card", "aria-labelledby": "progress-h" });
  const outcome = h("div", { id: "fit-outcome" });
  // Downloads, comparison, recovery check, design: kept across the outcome's re-renders.
  const tools = h("div", { id: "fit-tools" });
  const root = h("article", { id: "fit", dataset: { fit: id } },
    h("p", { class: "crumbs" }, h("a", { href: "#/fits" }, "← All fits")),
    heading, state, summary, meta, progress, outcome, tools);
  show(`Fit ${short(id)}`, root);

  let shownFinal = null;  // the report state the outcome was rendered with
  await followJob(`/v1/fits/${id}`, mine, summary, async (fit, datasetName, info) => {
    root.dataset.status = fit.status;
    renderState(fit, state, summary, mine);
    renderMeta(fit, meta, datasetName);
    renderProgress(fit, progress, info);
    progress.hidden = fit.status === "succeeded";  // the estimates below say it all
    if (fit.status === "succeeded" && !tools.hasChildNodes()) {
      tools.append(downloadsSection(fit, mine), compareSection(fit, mine), recoverySection(fit, info, mine),
        designSection(fit, mine));
    }
    if (ACTIVE.has(fit.status)) return false;
    // A succeeded fit's report is built after it: "being built…" until it is ready or failed.
    const report = fit.report || "none";
    if (shownFinal !== report) {
      shownFinal = report;
      await renderOutcome(fit, outcome, info, mine);
    } else if (report === "pending") {
      renderReportPending(fit);
    }
    return report !== "pending";
  });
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
        // A phase of the fit's own counts its iterations; the bootstrap's replicates (jobs of their
        // own, rolled up) have none to show.
        Number.isInteger(p.iteration)
          ? h("span", { class: "muted" }, " · iteration ", h("span", { id: "fit-iteration" }, String(iteration)),
            " of the fit")
          : null),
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

/** What a succeeded fit offers as files: the beliefs per time step (a job computes them on the
 * first request: followed here until ready), the fit as ArviZ InferenceData and its per-trial table.
 * Fetched with the key (so not plain links), then offered as a link to save. */
const DOWNLOADS = [
  { id: "beliefs-csv", label: "Beliefs per time step (CSV)", what: "the beliefs",
    path: (fit) => `/v1/fits/${fit}/beliefs?format=csv` },
  { id: "beliefs-parquet", label: "Beliefs (Parquet)", what: "the beliefs",
    path: (fit) => `/v1/fits/${fit}/beliefs?format=parquet` },
  { id: "inference-data", label: "InferenceData (netCDF)", what: "the InferenceData",
    path: (fit) => `/v1/fits/${fit}/inference-data` },
  { id: "trials-table", label: "Per-trial table (Parquet)", what: "the per-trial table",
    path: (fit) => `/v1/fits/${fit}/trials.parquet` },
];

function downloadsSection(fit, mine) {
  const out = h("div", { id: "downloads-status", "aria-live": "polite" });
  const failed = new Set();  // downloads whose computation failed: the next click asks for it again
  const fetchFile = async (d, button) => {
    button.disabled = true;
    out.replaceChildren(notice("info", `Preparing ${d.what}…`));
    try {
      const path = d.path(fit.id) + (failed.has(d.id) ? "&retry=true" : "");
      const response = await followGet(path, (pending) => {  // being computed by a job
        const p = pending.progress || {};
        const count = Number.isInteger(p.trials_done) && Number.isInteger(p.trials)
          ? `, ${p.trials_done} of ${p.trials} trials` : "";
        out.replaceChildren(notice("info", `Computing ${d.what} (${pending.status}${count})…`));
      }, () => mine === generation);
      if (response === null) return;
      failed.delete(d.id);
      const name = (/filename="([^"]+)"/.exec(response.headers.get("Content-Disposition") || "") || [])[1] || d.id;
      const blob = await response.blob();
      if (mine !== generation) return;
      out.replaceChildren(h("p", { class: "notice info", role: "status" }, `${capital(d.what)}: `,
        h("a", { href: blobUrl(blob), download: name, id: `saved-${d.id}` }, `save ${name}`),
        ` (${fmt(blob.size / 1024, 3)} kB)`));
    } catch (e) {
      if (e instanceof ApiError && e.status >= 500) failed.add(d.id);
      if (mine === generation && !(e instanceof ApiError && e.status === 401)) {
        out.replaceChildren(notice("error", `${capital(d.what)}: ${problemText(e)}`));
      }
    } finally {
      button.disabled = false;
    }
  };
  const buttons = DOWNLOADS.map((d) => {
    const button = h("button", { type: "button", class: "secondary", id: `download-${d.id}` }, d.label);
    button.addEventListener("click", () => fetchFile(d, button));
    return button;
  });
  return h("section", { class: "card", id: "downloads", "aria-labelledby": "downloads-h" },
    h("h2", { id: "downloads-h" }, "Downloads"),
    h("p", { class: "help" }, "The agent's belief at every time step under θ̂, for regressions against neural data "
      + "(computed once on the workers, then kept; columns in the docs' belief page), the fit for ArviZ "
      + "(arviz.from_netcdf: loo, compare) and one row per trial."),
    h("div", { class: "button-row" }, ...buttons), out);
}

/** The path and query of a Location on this origin (the key goes with the request), else null. */
function sameOrigin(location) {
  if (!location) return null;
  const url = new URL(location, window.location.href);
  if (url.origin !== window.location.origin) throw new Error(`the service pointed elsewhere (${url.origin})`);
  return url.pathname + url.search;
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

// ---------------------------------------------------------------- comparison and recovery check

const FOLLOW_MAX_MS = 10000;  // the longest wait between two polls of a 202's Location

/** A fresh Idempotency-Key (crypto.randomUUID needs a secure context; getRandomValues does not). */
function idempotencyKey() {
  return [...crypto.getRandomValues(new Uint8Array(16))].map((b) => b.toString(16).padStart(2, "0")).join("");
}

/** "Title: detail" of a problem (RFC 9457), or the error's message. */
function problemText(e) {
  const p = (e instanceof ApiError && e.problem) || {};
  if (p.title && p.detail) return `${p.title}: ${p.detail}`;
  return p.title || e.message;
}

/** POST a JSON body with an Idempotency-Key (api()'s retries after a 429 send the same one)
 * and, like the client's _follow (app/client/client.py), poll a 202's Location (this origin
 * only: the key goes with it) until the answer is final; a body still `queued`/`running` counts
 * as not ready. Null once the view has changed. */
async function postAndFollow(path, body, what, mine) {
  let response = await api(path, {
    method: "POST", as: "response", body: JSON.stringify(body),
    headers: { "Content-Type": "application/json", "Idempotency-Key": idempotencyKey() },
  });
  let target = null;
  let interval = POLL_MS;
  for (;;) {
    let answer = null;
    if (response.status !== 202) {
      answer = await response.json();
      if (!["queued", "running"].includes(answer?.status)) {
        if (["failed", "cancelled"].includes(answer?.status)) {
          throw new ApiError(500, { title: `${capital(what)} ${answer.status}`, detail: answer.error?.detail || "" });
        }
        return answer;
      }
    }
    target = sameOrigin(response.headers.get("Location")) || target;
    if (!target) throw new Error("the service answered 202 without a Location to poll");
    await sleep(retryAfterMs(response, interval));
    if (mine !== generation) return null;
    interval = Math.min(interval * 1.5, FOLLOW_MAX_MS);
    response = await api(target, { as: "response" });
  }
}

/** GET `path`; while it answers 202 (a job computing it), show each pending body with `onPending`
 * and poll its Location (this origin only: the key goes with it) after its Retry-After. The final
 * response, or null once no longer current. A 502–504 (the service restarting, the network
 * blinking while a job runs) is retried, slower, up to five times in a row. */
async function followGet(path, onPending, current) {
  let target = path;
  let failures = 0;
  for (;;) {
    let response;
    try {
      response = await api(target, { as: "response" });
      failures = 0;
    } catch (e) {
      if (!current() || (e instanceof ApiError && ![502, 503, 504].includes(e.status)) || failures >= 5) throw e;
      failures += 1;
      await sleep(Math.min(10000, POLL_MS * 2 ** failures));
      if (!current()) return null;
      continue;
    }
    if (!current()) return null;
    if (response.status !== 202) return response;
    const pending = await response.json();
    if (!current()) return null;
    onPending(pending);
    target = sameOrigin(response.headers.get("Location")) || target;
    await sleep(retryAfterMs(response, POLL_MS));
    if (!current()) return null;
  }
}

/** A 202's Retry-After in milliseconds (at most 30 s), else `fallback`. */
function retryAfterMs(response, fallback) {
  const retry = Number(response.headers.get("Retry-After"));
  return Number.isFinite(retry) && retry > 0 ? 1000 * Math.min(30, retry) : fallback;
}

/** What a fit fixes, in a few words, to tell the fits of one dataset apart in the list. */
function fitLabel(f) {
  const fixed = Object.keys(f.result?.fixed || f.options?.fixed || {});
  return `${short(f.id)} · ${f.ensemble.name} v${f.ensemble.version} · `
    + `${fixed.length ? `fixes ${fixed.join(", ")}` : "all free"}`
    + `${f.options?.subject ? ` · subject ${f.options.subject}` : ""}${f.finished_at ? ` · ${when(f.finished_at)}` : ""}`;
}

/** "Compare with…": the lab's other succeeded fits of this dataset; the chosen one is compared with
 * this fit (POST /v1/comparisons, this fit as `a`). */
function compareSection(fit, mine) {
  const select = h("select", { id: "compare-with", name: "compare-with" });
  const submit = h("button", { type: "submit", class: "secondary", id: "compare-submit", disabled: true }, "Compare");
  const out = h("div", { id: "comparison", "aria-live": "polite" });
  const controls = h("div", { class: "inline-form" }, h("p", { class: "muted" }, "Loading the other fits…"));
  const compare = async (other) => {
    submit.disabled = true;
    out.replaceChildren(notice("info", "Comparing…"));
    try {
      const c = await postAndFollow("/v1/comparisons", { fits: [fit.id, other] }, "the comparison", mine);
      if (c === null || mine !== generation) return;
      const pair = { thisId: fit.id, otherId: other, dataset: fit.dataset, mine, recompare: () => compare(other) };
      out.replaceChildren(comparisonView(c, pair));
    } catch (e) {
      if (mine === generation && !(e instanceof ApiError && e.status === 401)) {
        out.replaceChildren(notice("error", problemText(e)));
      }
    } finally {
      submit.disabled = false;
    }
  };
  const form = h("form", { id: "compare-form", onsubmit: (event) => {
    event.preventDefault();
    if (select.value) compare(select.value);
  } }, controls);
  loadAll(`/v1/fits?dataset=${encodeURIComponent(fit.dataset)}&status=succeeded`).then((fits) => {
    if (mine !== generation) return;
    const others = fits.filter((f) => f.id !== fit.id && f.status === "succeeded");
    if (!others.length) {
      controls.replaceChildren(h("p", { class: "muted", id: "compare-none" },
        "No other succeeded fit of this dataset to compare with: fit it again (say with a component fixed) first."));
      return;
    }
    select.replaceChildren(h("option", { value: "" }, "Choose a fit…"),
      ...others.map((f) => h("option", { value: f.id }, fitLabel(f))));
    select.addEventListener("change", () => { submit.disabled = !select.value; });
    controls.replaceChildren(h("div", { class: "field" }, h("label", { for: "compare-with" }, "Compare this fit with"), select),
      h("div", { class: "field actions" }, submit));
  }).catch((e) => {
    if (mine === generation && !(e instanceof ApiError && e.status === 401)) {
      controls.replaceChildren(notice("error", `The other fits could not be listed: ${problemText(e)}`));
    }
  });
  return h("section", { class: "card", id: "compare-section", "aria-labelledby": "compare-h" },
    h("h2", { id: "compare-h" }, "Compare with…"),
    h("p", { class: "help" }, "Which of two fits of this dataset explains it better: the likelihood-ratio test when "
      + "one fixes what the other fits (nested), Vuong's test otherwise. Computed from the stored results."),
    form, out);
}

/** The verdict, by how much, and the test. The API's differences are a − b (this fit − the other).
 * `pair`: {thisId, otherId, dataset, mine, recompare} (recompare: compare the two again). */
function comparisonView(c, pair) {
  const { thisId, otherId } = pair;
  const t = c.test || {};
  const name = { a: `this fit (${short(thisId)})`, b: `fit ${short(otherId)}` };
  const percent = `${fmt(100 * c.level, 3)} %`;
  let verdict;
  if (c.better === "neither") {
    verdict = `Neither fit explains the data significantly better at the ${percent} level.`;
  } else if (c.nested && c.better === c.smaller) {
    verdict = `${capital(name[c.better])} is better: the other's extra free components do not explain the data `
      + `significantly better at the ${percent} level.`;
  } else {
    verdict = `${capital(name[c.better])} explains the data better.`;
  }
  // "By how much", said from the better fit's side (or this fit's, when neither is).
  const sign = c.better === "b" ? -1 : 1;
  const signed = (v) => (typeof v === "number" ? sign * v : v);
  const side = c.better === "b" ? `ℓ(${short(otherId)}) − ℓ(${short(thisId)})` : `ℓ(${short(thisId)}) − ℓ(${short(otherId)})`;
  const by = `By ${side} = ${fmt(signed(c.log_likelihood_difference), 4)} ± ${fmt(c.monte_carlo_se, 2)} `
    + `(Monte Carlo se); ΔAIC ${fmt(signed(c.aic_difference), 4)}, ΔBIC ${fmt(signed(c.bic_difference), 4)} `
    + "(negative favours it).";
  const lr = t.test === "likelihood-ratio";
  const range = Array.isArray(t.p_value_range) ? ` (${fmt(t.p_value_range[0], 3)} to ${fmt(t.p_value_range[1], 3)} `
    + "within ± 2 Monte Carlo se)" : "";
  const stat = (term, value, id) => [h("dt", {}, term), h("dd", id ? { id } : {}, value)];
  return h("div", { class: "comparison", dataset: { better: c.better, test: t.test } },
    h("p", { class: "verdict", id: "comparison-verdict" }, h("strong", {}, verdict), " ", by),
    t.decided_by_monte_carlo_error
      ? h("p", { class: "notice warning", role: "status", id: "comparison-mc" },
        h("strong", {}, "The Monte Carlo error decides this verdict: "),
        "it changes within 2 Monte Carlo standard errors of the log-likelihoods, so the data alone do not settle it. "
        + "Fit both again with more particles before relying on it.")
      : null,
    h("dl", { class: "meta compact", id: "comparison-test" },
      ...stat("Test", lr ? `likelihood-ratio (nested: ${name[c.smaller] || "one"} fixes components the other fits)`
        : "Vuong (not nested; Schwarz-corrected)", "comparison-test-name"),
      ...stat(lr ? "Statistic 2 Δℓ" : "Statistic z", `${fmt(t.statistic, 4)} ± ${fmt(t.monte_carlo_se, 2)}`),
      ...(lr ? stat("df", String(t.df)) : stat("Trials", String(t.trials))),
      ...stat(lr ? "p value" : "p value (two-sided)", `${fmt(t.p_value, 3)}${range}`),
      ...stat("Δ log-likelihood (this − other)", `${fmt(c.log_likelihood_difference, 4)} ± ${fmt(c.monte_carlo_se, 2)}`),
      ...stat("ΔAIC / ΔBIC (this − other)", `${fmt(c.aic_difference, 4)} / ${fmt(c.bic_difference, 4)}`)),
    crossValidatedView(c.cross_validated, name, pair));
}

/** The two models on held-out trials, when both fits were cross-validated on the same folds
 * (POST /v1/fits/{id}/cross-validation with the same folds and seed); else a button that does it. */
function crossValidatedView(cv, name, pair) {
  if (!cv) {
    const root = h("div", { id: "comparison-cv" });
    const start = h("button", { type: "button", class: "secondary", id: "cross-validate-both",
                                onclick: () => crossValidateBoth(pair, name, root, start) }, "Cross-validate both");
    root.append(h("p", { class: "hint" }, "Cross-validate both fits on the same folds to compare them on held-out "
      + "trials too: each fold is fitted again as a job of its own on the workers (as long as the fit itself, "
      + "per fold), then the two are compared again. ", start));
    return root;
  }
  const verdict = cv.better === "neither"
    ? `On held-out trials neither predicts significantly better (${cv.folds} folds).`
    : `On held-out trials ${name[cv.better]} predicts better (${cv.folds} folds).`;
  return h("div", { id: "comparison-cv", dataset: { better: cv.better } },
    h("p", { class: "verdict" }, h("strong", {}, verdict), ` Held-out Δℓ (this − other) `
      + `${fmt(cv.log_likelihood_difference, 4)} ± ${fmt(cv.monte_carlo_se_of_difference, 2)} (Monte Carlo se); `
      + `z ${fmt(cv.statistic, 3)}, p ${fmt(cv.p_value, 3)} over ${cv.trials} trials.`),
    cv.decided_by_monte_carlo_error
      ? h("p", { class: "notice warning", role: "status" }, "The Monte Carlo error decides the held-out verdict.")
      : null);
}

const capital = (text) => text.charAt(0).toUpperCase() + text.slice(1);

const CV_DEFAULT_SPLIT = { folds: 5, seed: 0 };  // the API's defaults (app/schemas/cross_validations.py)

/** Cross-validate the two fits of a comparison on one split, follow both, then compare again. The
 * split is that of the newest cross-validation of either fit (so a fit cross-validated on it is not
 * fitted again), else 5 folds, seed 0. */
async function crossValidateBoth(pair, name, root, start) {
  const { thisId, otherId, dataset, mine, recompare } = pair;
  start.disabled = true;
  const status = h("div", { id: "cross-validation-progress", "aria-live": "polite" }, notice("info", "Starting…"));
  root.append(status);
  try {
    const live = new Set(["queued", "running", "succeeded"]);
    const existing = (await loadAll(`/v1/cross-validations?dataset=${encodeURIComponent(dataset)}`))
      .filter((x) => [thisId, otherId].includes(x.fit) && live.has(x.status));  // newest first
    const split = existing.length
      ? { folds: existing[0].options.folds, seed: existing[0].options.seed } : CV_DEFAULT_SPLIT;
    const jobs = [];
    for (const fitId of [thisId, otherId]) {
      const same = existing.find((x) => x.fit === fitId && x.options.folds === split.folds
                                        && x.options.seed === split.seed);
      jobs.push(same || await api(`/v1/fits/${fitId}/cross-validation`, {
        method: "POST", body: JSON.stringify(split),
        headers: { "Content-Type": "application/json", "Idempotency-Key": idempotencyKey() },
      }));
    }
    const who = (job) => (job.fit === thisId ? name.a : name.b);
    for (;;) {
      if (mine !== generation) return;
      status.replaceChildren(...jobs.map((job) => {
        const p = job.progress || {};
        return h("p", { class: "progress-line", dataset: { fit: job.fit, status: job.status } },
          `${capital(who(job))}: ${job.status}, fold ${p.folds_done ?? 0} of ${p.folds_total ?? split.folds} fitted.`);
      }));
      const stopped = jobs.find((job) => job.status === "failed" || job.status === "cancelled");
      if (stopped) {
        throw new ApiError(500, { title: `The cross-validation of ${who(stopped)} ${stopped.status}`,
                                  detail: stopped.error?.detail || "" });
      }
      if (jobs.every((job) => job.status === "succeeded")) break;
      await sleep(POLL_MS);
      if (mine !== generation) return;
      for (const [i, job] of jobs.entries()) {
        if (ACTIVE.has(job.status)) jobs[i] = await api(`/v1/cross-validations/${job.id}`);
      }
    }
    await recompare();
  } catch (e) {
    if (mine === generation && !(e instanceof ApiError && e.status === 401)) {
      status.replaceChildren(notice("error", problemText(e)));
      start.disabled = false;
    }
  }
}

/** "Check this design": simulate at θ̂ with the dataset's own trials and fit each replicate
 * (POST /v1/fits/{id}/recovery); its progress, then bias, spread and interval coverage per
 * parameter and the figure. This fit's earlier checks are listed (the API filters by dataset). */
function recoverySection(fit, info, mine) {
  const replicates = h("input", { id: "recovery-replicates", name: "replicates", type: "number", min: "2",
                                  max: "100", step: "1", value: "20", required: true, inputmode: "numeric" });
  const submit = h("button", { type: "submit", class: "secondary", id: "start-recovery" }, "Check this design");
  const status = h("div", { "aria-live": "polite" });
  const list = h("div", { id: "recoveries" }, h("p", { class: "muted" }, "Loading this fit's checks…"));
  const detail = h("div", { id: "recovery-detail" });
  let checks = [];
  let watching = 0;  // the check shown; an older watch stops itself
  let listed = null;  // what the list shows: re-rendered only on a change, so a poll keeps the focus

  function open(check) {
    const me = ++watching;
    watchRecovery(check, detail, info, () => mine === generation && me === watching, (latest) => {
      checks = checks.map((c) => (c.id === latest.id ? latest : c));
      renderList();
    });
  }

  function renderList() {
    const signature = JSON.stringify(checks.map((c) => [c.id, c.status]));
    if (signature === listed) return;
    listed = signature;
    if (!checks.length) {
      list.replaceChildren(h("p", { class: "muted" }, "No checks of this fit yet."));
      return;
    }
    list.replaceChildren(h("ul", { class: "fit-list", id: "recovery-list" }, checks.map((c) => h("li", {},
      h("button", { type: "button", class: "link-like", dataset: { recovery: c.id },
                    "aria-label": `recovery check ${short(c.id)}, ${c.status}`, onclick: () => open(c) },
        badge(c.status), h("span", { class: "mono" }, short(c.id)),
        ` · ${c.progress?.replicates_total ?? c.options?.replicates ?? "?"} replicates · ${when(c.created_at)}`)))));
  }

  const form = h("form", { id: "recovery-form", class: "inline-form", onsubmit: async (event) => {
    event.preventDefault();
    const n = Number(replicates.value);
    if (!Number.isInteger(n) || n < 2 || n > 100) {
      status.replaceChildren(notice("error", "Replicates: a whole number from 2 to 100."));
      return;
    }
    submit.disabled = true;
    status.replaceChildren();
    try {
      const check = await api(`/v1/fits/${fit.id}/recovery`, {
        method: "POST", body: JSON.stringify({ replicates: n }),
        headers: { "Content-Type": "application/json", "Idempotency-Key": idempotencyKey() },
      });
      if (mine !== generation) return;
      checks = [check, ...checks.filter((c) => c.id !== check.id)];
      renderList();
      open(check);
    } catch (e) {
      if (mine === generation && !(e instanceof ApiError && e.status === 401)) {
        status.replaceChildren(notice("error", `Check refused: ${problemText(e)}`));
      }
    } finally {
      submit.disabled = false;
    }
  } },
  h("div", { class: "field" }, h("label", { for: "recovery-replicates" }, "Replicates (2–100)"), replicates),
  h("div", { class: "field actions" }, submit));

  loadAll(`/v1/recoveries?dataset=${encodeURIComponent(fit.dataset)}`).then((all) => {
    if (mine !== generation) return;
    const known = new Set(checks.map((c) => c.id));  // one started meanwhile stays first
    checks = [...checks, ...all.filter((c) => c.fit === fit.id && !known.has(c.id))];
    renderList();
    if (checks.length && !detail.hasChildNodes()) open(checks[0]);
  }).catch((e) => {
    if (mine === generation && !(e instanceof ApiError && e.status === 401)) {
      list.replaceChildren(notice("error", `This fit's checks could not be listed: ${problemText(e)}`));
    }
  });

  return h("section", { class: "card", id: "recovery-section", "aria-labelledby": "recovery-h" },
    h("h2", { id: "recovery-h" }, "Check this design"),
    h("p", { class: "help" }, "Can these trials identify θ? The service simulates the fitted agent at θ̂ with this "
      + "dataset's own trials and fits each simulated dataset as this fit was fitted (each replicate is as long as "
      + "this fit). A small spread and about 90 % of the intervals holding θ̂ say the design pins a parameter down."),
    form, status, h("h3", {}, "Checks of this fit"), list, detail);
}

/** Show one check, polled while it runs (with a cancel button), then its table and figure. */
async function watchRecovery(check, container, info, current, changed) {
  const root = h("div", { id: "recovery", class: "recovery", dataset: { recovery: check.id, status: check.status } });
  const head = h("div", { class: "state-row" });
  const body = h("div", {});
  root.append(h("h3", {}, "Check ", h("span", { class: "mono" }, short(check.id))), head, body);
  container.replaceChildren(root);
  let shownStatus = null;
  let failures = 0;
  for (;;) {
    root.dataset.status = check.status;
    renderRecoveryHead(check, head, current);
    if (ACTIVE.has(check.status)) {
      body.replaceChildren(recoveryProgress(check));
    } else if (shownStatus !== check.status) {
      shownStatus = check.status;
      await renderRecoveryOutcome(check, body, info, current);
      return;
    }
    await sleep(POLL_MS);
    if (!current()) return;
    try {
      check = await api(`/v1/recoveries/${check.id}`);
      failures = 0;
    } catch (e) {
      if (!current() || (e instanceof ApiError && e.status < 500)) {
        if (current() && !(e instanceof ApiError && e.status === 401)) body.replaceChildren(notice("error", problemText(e)));
        return;
      }
      failures += 1;  // the service is restarting: keep trying, slower
      await sleep(Math.min(10000, POLL_MS * 2 ** failures));
      continue;
    }
    if (!current()) return;
    changed(check);
  }
}

function renderRecoveryHead(check, head, current) {
  const children = [badge(check.status)];
  if (ACTIVE.has(check.status)) {
    const cancel = h("button", { type: "button", class: "secondary", id: "cancel-recovery",
                                 disabled: check.cancel_requested, onclick: async () => {
      cancel.disabled = true;
      try {
        await api(check.links?.cancel || `/v1/recoveries/${check.id}/cancel`, { method: "POST" });
      } catch (e) {
        if (current() && !(e instanceof ApiError && e.status === 401)) {
          head.append(notice("error", `Cancel refused: ${problemText(e)}`));
        }
      }
    } }, check.cancel_requested ? "Cancelling…" : "Cancel check");
    children.push(cancel);
  }
  head.replaceChildren(...children);
}

function recoveryProgress(check) {
  const p = check.progress || {};
  const total = p.replicates_total ?? check.options?.replicates ?? 0;
  const done = p.replicates_done ?? 0;
  const running = p.replicates_running ?? 0;
  const line = check.status === "queued" && !done && !running
    ? `Queued: replicate ${done} of ${total} fitted; waiting for the workers.`
    : done === total && total > 0
      ? `Replicate ${done} of ${total} fitted; summarising…`
      : `Replicate ${done} of ${total} fitted${running ? `, ${running} running` : ""}.`;
  return h("div", { class: "progress-line" },
    h("label", { for: "recovery-bar", id: "recovery-progress" }, line),
    h("progress", { id: "recovery-bar", max: String(total || 1), value: String(Math.min(done, total || 1)) }));
}

async function renderRecoveryOutcome(check, body, info, current) {
  if (check.status === "failed") {
    body.replaceChildren(notice("error", "The check failed: ", check.error?.detail || check.error?.title || "no reason recorded"));
    return;
  }
  if (check.status === "cancelled") {
    body.replaceChildren(notice("info", "The check was cancelled."));
    return;
  }
  const r = check.result || {};
  const pct = (v) => (typeof v === "number" ? `${Math.round(100 * v)} %` : "–");
  const rows = Object.entries(r.per_parameter || {}).map(([name, p]) => h("tr", { dataset: { parameter: name } },
    h("th", { scope: "row", class: "mono" }, name),
    h("td", { class: "num" }, fmt(p.truth)),
    h("td", { class: "num" }, fmt(p.bias)),
    h("td", { class: "num" }, fmt(p.spread)),
    h("td", { class: "num", dataset: { held: name } }, `${p.held}/${p.intervals}`,
      h("span", { class: "muted" }, ` (${pct(p.coverage_90)})`)),
    h("td", {}, info[name]?.unit || "")));
  const title = "Each replicate's estimate and 90 % interval against θ̂";
  const img = h("img", { alt: title });
  const link = h("a", { class: "figure-link" }, img);
  const figure = h("figure", { class: "figure wide", id: "recovery-figure" }, link, h("figcaption", {}, title));
  body.replaceChildren(
    h("p", {}, `${r.replicates} replicates simulated at θ̂, ${r.converged} of them converged.`),
    table("Per parameter: θ̂ simulated at, the replicates' bias and spread, and how many of their 90 % intervals "
      + "held θ̂", ["Parameter", "θ̂", "Bias", "Spread", "Intervals held", "Unit"], rows,
    { id: "recovery-table", class: "params" }),
    figure);
  if (!check.links?.plot) return;
  try {
    const url = blobUrl(await api(check.links.plot, { as: "blob" }));
    if (!current()) return;
    img.src = url;
    link.href = url;
    link.target = "_blank";
    link.rel = "noopener";
    link.setAttribute("aria-label", `${title} (opens the image)`);
  } catch (e) {
    if (current()) figure.replaceChildren(notice("error", `The figure could not be loaded: ${problemText(e)}`));
  }
}

// ---------------------------------------------------------------- which trials next

/** A design grid's list as the API takes it: numbers separated by commas, blanks and the minus
 * sign (−) as typed allowed; "" for the service's default. */
const gridList = (text) => text.replace(/\u2212/g, "-").replace(/\s+/g, "").replace(/^,+|,+$/g, "");

/** "Which trials next?" (GET /v1/fits/{id}/design): per parameter the candidate trial type
 * (target distance × bearing) whose further trials narrow its interval most, and how many of them
 * would halve it. The first request for a grid starts a job (202): its Location is polled, with
 * the progress shown, until the design (200); then its figure (the .png of the same query). */
function designSection(fit, mine) {
  const distances = h("input", { id: "design-distances", name: "distances", type: "text", autocomplete: "off",
                                 spellcheck: "false", placeholder: "1, 1.75, 2.5, 3.25, 4", inputmode: "decimal" });
  const bearings = h("input", { id: "design-bearings", name: "bearings", type: "text", autocomplete: "off",
                                spellcheck: "false", placeholder: "-40, -20, 0, 20, 40", inputmode: "decimal" });
  const perCandidate = h("input", { id: "design-per-candidate", name: "per_candidate", type: "number", min: "4",
                                    max: "64", step: "1", value: "16", required: true, inputmode: "numeric" });
  const submit = h("button", { type: "submit", class: "secondary", id: "design-submit" }, "Which trials next?");
  const out = h("div", { id: "design", "aria-live": "polite" });
  let asking = 0;  // the request shown; an older one stops itself

  async function ask(retry) {
    const n = Number(perCandidate.value);
    if (!Number.isInteger(n) || n < 4 || n > 64) {
      out.replaceChildren(notice("error", "Trials per type: a whole number from 4 to 64."));
      return;
    }
    const query = [["distances", gridList(distances.value)], ["bearings", gridList(bearings.value)]]
      .filter(([, v]) => v).map(([k, v]) => `${k}=${encodeURIComponent(v).replace(/%2C/gi, ",")}`);
    query.push(`per_candidate=${n}`);
    if (retry) query.push("retry=true");
    const me = ++asking;
    const current = () => mine === generation && me === asking;
    out.dataset.status = "pending";
    out.replaceChildren(notice("info", "Asking the service…"));
    submit.disabled = true;
    try {
      const plan = await followDesign(`/v1/fits/${fit.id}/design?${query.join("&")}`, out, current);
      if (plan === null || !current()) return;
      await renderDesign(plan, out, current);
    } catch (e) {
      if (!current() || (e instanceof ApiError && e.status === 401)) return;
      out.dataset.status = "failed";
      const failed = e instanceof ApiError && String(e.problem?.type || "").endsWith("/design-failed");
      out.replaceChildren(notice("error", `The design could not be computed: ${problemText(e)}`),
        failed ? h("button", { type: "button", class: "secondary", id: "design-retry", onclick: () => ask(true) },
          "Compute it again") : null);
    } finally {
      if (me === asking) submit.disabled = false;
    }
  }

  const form = h("form", { id: "design-form", class: "inline-form", onsubmit: (event) => {
    event.preventDefault();
    ask(false);
  } },
  h("div", { class: "field" }, h("label", { for: "design-distances" }, "Target distances (m)"), distances),
  h("div", { class: "field" }, h("label", { for: "design-bearings" }, "Target bearings (°)"), bearings),
  h("div", { class: "field" }, h("label", { for: "design-per-candidate" }, "Trials per type (4–64)"), perCandidate),
  h("div", { class: "field actions" }, submit));

  return h("section", { class: "card", id: "design-section", "aria-labelledby": "design-h" },
    h("h2", { id: "design-h" }, "Which trials next?"),
    h("p", { class: "help" }, "For each candidate trial type (a target distance × bearing) the service simulates "
      + "trials of the fitted agent at θ̂ and works out how much more trials of that type would narrow each "
      + "parameter's 90 % interval. Distances and bearings (+ to the left) are numbers separated by commas; leave "
      + "a list empty for 5 values over the task's range. The first request for "
      + "a grid is computed by a worker (minutes, more with more types and trials per type), later ones are "
      + "answered at once."),
    form, out);
}

/** GET the design, polling a 202's Location with the job's progress shown (see followGet), until
 * the design; null once no longer current. */
async function followDesign(path, out, current) {
  const response = await followGet(path, (pending) => out.replaceChildren(designProgress(pending)), current);
  return response === null ? null : response.json();
}

function designProgress(pending) {
  const p = pending.progress || {};
  const hasStep = Number.isInteger(p.step) && Number.isInteger(p.steps);
  const line = pending.status === "queued" || !hasStep
    ? "Queued: waiting for a worker to compute the design."
    : `Computing: step ${p.step} of ${p.steps} (the recorded trials, then each candidate type).`;
  return h("div", { class: "progress-line" },
    h("label", { for: "design-bar", id: "design-progress" }, line),
    h("progress", { id: "design-bar", max: String(hasStep ? p.steps || 1 : 1), value: String(hasStep ? p.step : 0) }));
}

/** "x % between networks", or "" when the share is unknown. */
function betweenText(share) {
  return typeof share === "number" && Number.isFinite(share) ? ` (${Math.round(100 * share)} % between networks)` : "";
}

async function renderDesign(plan, out, current) {
  const grid = plan.grid || {};
  const where = (cell) => `${fmt(cell?.distance, 3)} m × ${fmt(cell?.bearing_deg, 3)}°`;
  const halve = (n, share, why) => (Number.isInteger(n) ? h("span", {}, String(n))
    : h("span", { class: "muted" }, why === "too little information"
      ? "not reachable: these trial types carry too little information about it"
      : `not reachable by more trials${betweenText(share)}`));
  const rows = Object.entries(plan.per_parameter || {}).map(([name, p]) => h("tr", { dataset: { parameter: name } },
    h("th", { scope: "row", class: "mono" }, name),
    h("td", { class: "num", dataset: { best: name } }, where(p.best)),
    h("td", { class: "num" }, fmt(p.best?.interval_ratio, 3)),
    h("td", { class: "num", dataset: { halve: name } }, halve(p.trials_to_halve_interval, p.between_network_share, p.not_reachable_because)),
    h("td", { class: "num" }, fmt(p.recorded_mix_interval_ratio, 3),
      h("span", { class: "muted" }, ` (${Number.isInteger(p.recorded_mix_trials_to_halve_interval)
        ? `${p.recorded_mix_trials_to_halve_interval} to halve it` : "not reachable"})`))));
  const candidates = (plan.candidates || []).length;
  const title = "Interval ratio over target distance × bearing, per parameter (lower is better; the best type marked)";
  const img = h("img", { alt: title });
  const link = h("a", { class: "figure-link" }, img);
  const figure = h("figure", { class: "figure wide", id: "design-figure" }, link, h("figcaption", {}, title));
  out.dataset.status = "ready";
  out.replaceChildren(
    h("p", { id: "design-summary" }, `${candidates} candidate trial types (${(grid.distances || []).length} distances × `
      + `${(grid.bearings_deg || []).length} bearings, ${plan.per_candidate} simulated trials each) at θ̂; `
      + `${plan.recorded_trials} trials recorded.`),
    table("Per parameter: the trial type whose further trials narrow its interval most. Interval ratio: the 90 % "
      + "interval's width after as many more trials of the type as were recorded, over its width now (lower is "
      + "better). Not reachable: no number of further trials halves it, as wherever much of the uncertainty lies "
      + "between the ensemble's networks (more trials do not shrink that part).",
    ["Parameter", "Best trial type", "Interval ratio", "More trials to halve it", "Like the recorded trials"],
    rows, { id: "design-table", class: "params" }),
    figure);
  if (!plan.links?.plot) return;
  try {
    const url = blobUrl(await api(plan.links.plot, { as: "blob" }));
    if (!current()) return;
    img.src = url;
    link.href = url;
    link.target = "_blank";
    link.rel = "noopener";
    link.setAttribute("aria-label", `${title} (opens the image)`);
  } catch (e) {
    if (current()) figure.replaceChildren(notice("error", `The figure could not be loaded: ${problemText(e)}`));
  }
}

// ---------------------------------------------------------------- group fits

/** "2 of 3 cells fitted, 1 running", from a group fit's rolled-up progress. */
function cellsText(group) {
  const p = group.progress || {};
  const total = p.cells_total ?? group.options?.cells ?? 0;
  const done = p.cells_done ?? 0;
  if (group.status === "succeeded") return `${total} cell${total === 1 ? "" : "s"} fitted`;
  const running = p.cells_running ?? 0;
  return `${done} of ${total} cells fitted${running ? `, ${running} running` : ""}`;
}

/** The group model in a few words: which components are fixed or shared (the rest random), and the effects. */
function groupModelText(options) {
  const model = options?.model || {};
  const by = { fixed: [], shared: [] };
  for (const [name, role] of Object.entries(model.roles || {})) if (by[role]) by[role].push(name);
  const parts = [];
  if (by.fixed.length) parts.push(`fixed: ${by.fixed.join(", ")}`);
  if (by.shared.length) parts.push(`shared: ${by.shared.join(", ")}`);
  parts.push(parts.length ? "the others random" : "every component random");
  if ((model.effects || []).length) {
    parts.push(`condition effects on ${model.effects.join(", ")}${model.reference ? ` (against ${model.reference})` : ""}`);
  }
  return parts.join("; ");
}

async function groupFitsView(mine, chosen) {
  const region = h("div", { id: "group-fits" }, h("p", { class: "muted" }, "Loading group fits…"));
  const form = h("details", { class: "card", id: "group-fit-start" }, h("summary", {}, "Start a group fit"),
    h("p", { class: "muted" }, "Loading datasets…"));
  if (chosen) form.open = true;
  show("Group fits", h("h1", {}, "Group fits"),
    h("p", { class: "help" }, "A group fit fits a dataset's subjects together: each subject (or subject and condition) "
      + "is fitted as its own job, then the population's median, the spread between subjects and the condition "
      + "effects are estimated from them. Start one below, with the API (POST /v1/group-fits) or the Python client."),
    form,
    region);
  let formBuilt = false;
  await refreshLoop(mine, async () => {
    const [groups, datasets] = await Promise.all([loadAll("/v1/group-fits"), loadAll("/v1/datasets")]);
    if (mine !== generation) return false;
    if (!formBuilt) {  // once: a refresh must not reset what the lab is choosing
      formBuilt = true;
      const theta = await thetaInfo(await api("/v1/ensembles/firefly@default"));
      if (mine !== generation) return false;
      groupFitForm(form, datasets, Object.values(theta), chosen);
    }
    const names = new Map(datasets.map((d) => [d.id, d.name || d.filename || short(d.id)]));
    region.replaceChildren(groups.length === 0
      ? notice("info", "No group fits yet: start one above, or with the API (POST /v1/group-fits), on a dataset "
        + "with a subject column.")
      : table(`${groups.length} group fit${groups.length === 1 ? "" : "s"}, newest first`,
        ["Group fit", "Dataset", "Status", "Cells", "Model", "Created", "Finished"],
        groups.map((g) => h("tr", { dataset: { groupFit: g.id } },
          h("th", { scope: "row" }, h("a", { href: `#/group-fits/${g.id}`, class: "mono" }, short(g.id))),
          h("td", {}, names.get(g.dataset) || short(g.dataset)),
          h("td", {}, badge(g.status)),
          h("td", {}, cellsText(g)),
          h("td", { class: "muted" }, groupModelText(g.options)),
          h("td", {}, when(g.created_at)),
          h("td", {}, when(g.finished_at)))),
        { id: "group-fits-table" }));
    return groups.some((g) => ACTIVE.has(g.status));
  });
}

const subjectsOf = (dataset) => dataset.summary?.subjects || [];

/** The form that starts a group fit (POST /v1/group-fits) on one of the lab's datasets of two or
 * more subjects: each θ component random (the default), shared or fixed (at a value, else its
 * prior box's centre), and, for a dataset with a condition column, the components whose
 * population median shifts with the condition. The cells get the fit's default options. */
function groupFitForm(container, datasets, theta, chosen) {
  const eligible = datasets.filter((d) => subjectsOf(d).length >= 2);
  const summary = container.querySelector("summary");
  if (eligible.length === 0) {
    container.replaceChildren(summary, notice("info", "No dataset has two or more subjects: upload one with a "
      + "`subject` column (and a `condition` column for condition effects)."));
    return;
  }
  const status = h("div", { "aria-live": "polite" });
  const datasetSelect = h("select", { id: "group-dataset", name: "dataset" }, eligible.map((d) =>
    h("option", { value: d.id, selected: d.id === chosen },
      `${d.name || d.filename || short(d.id)} · ${subjectsOf(d).length} subjects · ${d.n_trials} trials`)));
  const rows = theta.map((c) => {
    const role = h("select", { id: `role-${c.name}`, name: `role-${c.name}`, "aria-label": `${c.name}: role` },
      ["random", "shared", "fixed"].map((r) => h("option", { value: r }, r)));
    const value = h("input", { id: `fixed-${c.name}`, name: `fixed-${c.name}`, type: "number", step: "any",
                               min: String(c.low), max: String(c.high), disabled: true,
                               placeholder: "box centre",
                               "aria-label": `${c.name}: fixed value` });
    const effect = h("input", { id: `effect-${c.name}`, name: `effect-${c.name}`, type: "checkbox",
                                "aria-label": `${c.name}: shifts with the condition` });
    role.addEventListener("change", () => {
      value.disabled = role.value !== "fixed";
      effect.disabled = role.value === "fixed" || !hasConditions();
      if (effect.disabled) effect.checked = false;
    });
    return { c, role, value, effect };
  });
  const hasConditions = () => (eligible.find((d) => d.id === datasetSelect.value)?.summary?.columns || [])
    .includes("condition");
  const effectsHead = h("span", {}, "Shifts with the condition");  // table() puts it in its <th>
  function conditionsChanged() {
    const on = hasConditions();
    effectsHead.closest("th").hidden = !on;
    for (const r of rows) {
      r.effect.closest("td").hidden = !on;
      r.effect.disabled = !on || r.role.value === "fixed";
      if (r.effect.disabled) r.effect.checked = false;
    }
  }
  datasetSelect.addEventListener("change", conditionsChanged);
  const submit = h("button", { type: "submit", class: "primary", id: "group-fit-submit" }, "Start group fit");
  const form = h("form", { id: "group-fit-form", onsubmit: async (event) => {
    event.preventDefault();
    const roles = {};
    const fixed = {};
    const effects = [];
    for (const { c, role, value, effect } of rows) {
      if (role.value !== "random") roles[c.name] = role.value;
      if (role.value === "fixed" && value.value !== "") fixed[c.name] = Number(value.value);
      if (effect.checked) effects.push(c.name);
    }
    submit.disabled = true;
    status.replaceChildren(notice("info", "Starting the group fit…"));
    try {
      const group = await api("/v1/group-fits", {
        method: "POST", headers: { "Content-Type": "application/json", "Idempotency-Key": idempotencyKey() },
        body: JSON.stringify({ dataset: datasetSelect.value, model: { roles, effects }, fixed }),
      });
      location.hash = `#/group-fits/${group.id}`;
    } catch (e) {
      if (!(e instanceof ApiError && e.status === 401)) status.replaceChildren(notice("error", `Group fit refused: ${problemText(e)}`));
      submit.disabled = false;
    }
  } },
  h("div", { class: "field" }, h("label", { for: "group-dataset" }, "Dataset"), datasetSelect),
  table("Each component's role in the group model", ["Component", "Role", "Fixed value", effectsHead],
    rows.map(({ c, role, value, effect }) => h("tr", { dataset: { parameter: c.name } },
      h("th", { scope: "row" }, c.name, h("div", { class: "muted small" },
        `${c.description || ""}${c.unit ? ` (${c.unit})` : ""} · box [${fmt(c.low, 3)}, ${fmt(c.high, 3)}]`)),
      h("td", {}, role), h("td", {}, value), h("td", {}, effect))),
    { id: "group-roles" }),
  h("p", { class: "help" }, "Random: each subject its own value, drawn from the population. Shared: one value for "
    + "every subject. Fixed: held at the value given (else its prior box's centre) in every cell's fit. A shift "
    + "with the condition is measured against the first condition in sorted order; each cell is fitted with the "
    + "fit's default options."),
  h("div", { class: "field actions" }, submit),
  status);
  container.replaceChildren(summary, form);
  conditionsChanged();
}

/** One group fit: polled every second while queued or running (its cells rolled up, a cancel
 * button), then the population, the condition effects with their test, each subject's shrunk
 * estimate and the forest plot. */
async function groupFitView(id, mine) {
  const state = h("div", { id: "group-state", class: "state-row" });
  const summary = h("p", { id: "group-summary", class: "summary", "aria-live": "polite" });
  const meta = h("dl", { id: "group-meta", class: "meta" });
  const progress = h("section", { id: "group-progress", class: "card", "aria-labelledby": "group-progress-h" });
  const outcome = h("div", { id: "group-outcome" });
  const root = h("article", { id: "group-fit", dataset: { groupFit: id } },
    h("p", { class: "crumbs" }, h("a", { href: "#/group-fits" }, "← All group fits")),
    h("h1", {}, "Group fit ", h("span", { class: "mono" }, short(id))), state, summary, meta, progress, outcome);
  show(`Group fit ${short(id)}`, root);

  await followJob(`/v1/group-fits/${id}`, mine, summary, async (group, datasetName, info) => {
    root.dataset.status = group.status;
    renderGroupState(group, state, summary, mine);
    renderGroupMeta(group, meta, datasetName);
    renderGroupProgress(group, progress);
    progress.hidden = group.status === "succeeded";
    if (ACTIVE.has(group.status)) return false;
    await renderGroupOutcome(group, outcome, info, mine);
    return true;
  });
}

function renderGroupState(group, state, summary, mine) {
  const children = [badge(group.status)];
  if (ACTIVE.has(group.status)) {
    const cancel = h("button", { type: "button", class: "secondary", id: "cancel-group-fit",
                                 disabled: group.cancel_requested, onclick: async () => {
      cancel.disabled = true;
      try {
        await api(group.links?.cancel || `/v1/group-fits/${group.id}/cancel`, { method: "POST" });
      } catch (e) {
        if (mine === generation && !(e instanceof ApiError && e.status === 401)) {
          summary.textContent = `Cancel refused: ${problemText(e)}`;
        }
      }
    } }, group.cancel_requested ? "Cancelling…" : "Cancel group fit");
    children.push(cancel);
  }
  state.replaceChildren(...children);
  const joining = group.progress?.stage === "joining";
  const text = {
    queued: "Queued: waiting for the workers.",
    running: joining ? "Running: every cell fitted; joining them into the population." : `Running: ${cellsText(group)}.`,
    succeeded: "Succeeded.", failed: "Failed.", cancelled: "Cancelled.",
  }[group.status] || group.status;
  if (summary.textContent !== text) summary.textContent = text;
}

function renderGroupMeta(group, meta, datasetName) {
  const o = group.options || {};
  const fit = o.options || {};
  const fixed = Object.entries(o.fixed || {});
  const row = (term, ...value) => [h("dt", {}, term), h("dd", {}, ...value)];
  meta.replaceChildren(
    ...row("Dataset", h("a", { href: "#/datasets" }, datasetName || short(group.dataset))),
    ...row("Ensemble", `${group.ensemble.name} v${group.ensemble.version}`,
      group.ensemble.ref ? h("span", { class: "muted" }, ` (${group.ensemble.ref})`) : null),
    ...row("Model", groupModelText(o)),
    ...row("Cells", `${o.cells ?? "?"} (${o.condition_column ? "a subject in one condition each" : "one per subject"})`),
    ...(fixed.length ? row("Fixed at", fixed.map(([n, v]) => `${n} = ${fmt(v)}`).join(", ")) : []),
    ...row("Each cell's fit", `${fit.particles ?? "?"} particles, up to ${fit.max_iterations ?? "?"} EM iterations`
      + `${fit.optimizer === "scoring" ? " then Fisher scoring" : fit.optimizer ? ` (${fit.optimizer})` : ""}`
      + `${fit.starts > 1 ? `, ${fit.starts} starts` : ""}`),
    ...row("Created", when(group.created_at)),
    ...row("Started", when(group.started_at)),
    ...row("Finished", when(group.finished_at)));
}

function renderGroupProgress(group, section) {
  const p = group.progress || {};
  const total = p.cells_total ?? group.options?.cells ?? 0;
  const done = p.cells_done ?? 0;
  const running = p.cells_running ?? 0;
  const line = group.status === "queued" && !done && !running
    ? `Queued: cell ${done} of ${total} fitted; waiting for the workers.`
    : p.stage === "joining" || (done === total && total > 0)
      ? `Cell ${done} of ${total} fitted; joining them…`
      : `Cell ${done} of ${total} fitted${running ? `, ${running} running` : ""}.`;
  const cells = p.cells || [];
  section.replaceChildren(
    h("h2", { id: "group-progress-h" }, ACTIVE.has(group.status) ? "Progress" : "Last progress"),
    h("div", { class: "progress-line" },
      h("label", { for: "group-bar", id: "group-progress-line" }, line),
      h("progress", { id: "group-bar", max: String(total || 1), value: String(Math.min(done, total || 1)) })),
    cells.length
      ? table("The cells: each fitted on its own trials", ["Cell", "Subject", "Condition", "Status", "Progress"],
        cells.map((c) => h("tr", { dataset: { cell: String(c.cell) } },
          h("th", { scope: "row", class: "mono" }, String(c.cell)),
          h("td", {}, c.subject ?? "–"),
          h("td", {}, c.condition ?? "–"),
          h("td", {}, badge(c.status)),
          h("td", {}, c.status === "running" ? phaseStep(c) || "starting" : c.status === "failed"
            ? c.error?.detail || "failed" : ""))),
        { id: "group-cells" })
      : null);
}

async function renderGroupOutcome(group, outcome, info, mine) {
  if (group.status === "failed") {
    outcome.replaceChildren(notice("error", "The group fit failed: ",
      group.error?.detail || group.error?.title || "no reason recorded"));
    return;
  }
  if (group.status === "cancelled") {
    outcome.replaceChildren(notice("info", "The group fit was cancelled."));
    return;
  }
  const r = group.result || {};
  const components = r.components || {};
  const interval = (pair) => (Array.isArray(pair) ? `[${fmt(pair[0])}, ${fmt(pair[1])}]` : "–");
  const population = Object.entries(r.population || {}).map(([name, p]) => {
    const role = components[name]?.role || "";
    const scale = components[name]?.scale;
    return h("tr", { dataset: { parameter: name } },
      h("th", { scope: "row", class: "mono" }, name),
      h("td", { dataset: { role: name } }, role),
      h("td", { class: "num" }, fmt(p.mean)),
      h("td", { class: "num" }, interval(p.interval_90)),
      h("td", { class: "num", dataset: { spread: name } }, role === "random" ? fmt(p.spread, 3) : h("span", { class: "muted" }, "–"),
        role === "random" && scale ? h("span", { class: "muted" }, ` (${scale})`) : null),
      h("td", { class: "num" }, role === "random" ? interval(p.spread_interval_90) : ""),
      h("td", {}, info[name]?.unit || ""));
  });
  const effects = Object.entries(r.effects || {}).flatMap(([name, e]) => {
    const shifts = Object.entries(e.shifts || {});
    const t = e.test || {};
    return shifts.map(([condition, s], i) => h("tr", { dataset: { effect: name, condition } },
      i === 0 ? h("th", { scope: "row", class: "mono", rowSpan: shifts.length }, name) : null,
      h("td", {}, `${condition}`, h("span", { class: "muted" }, ` against ${e.reference ?? "the reference"}`)),
      h("td", { class: "num" }, fmt(s.shift, 3)),
      h("td", { class: "num" }, interval(s.interval_90)),
      h("td", { class: "num" }, fmt(s.median)),
      i === 0 ? h("td", { rowSpan: shifts.length, dataset: { test: name } },
        `p = ${fmt(t.p_value, 3)}`, h("span", { class: "muted" }, ` (χ² ${fmt(t.statistic, 3)}, df ${t.df ?? "–"})`)) : null));
  });
  const names = Object.keys(r.population || {});
  const subjects = (r.subjects || []).map((s) => h("tr", { dataset: { subject: s.subject } },
    h("th", { scope: "row" }, s.subject),
    r.conditions?.some((c) => c !== null) ? h("td", {}, s.condition ?? "–") : null,
    names.map((n) => h("td", { class: "num" }, fmt(s.estimates?.[n]),
      h("span", { class: "muted" }, ` (${fmt(s.independent?.estimates?.[n])})`)))));
  const warnings = r.warnings || [];
  const title = "Forest plot: each subject's own estimate beside its shrunk one, and the population's median";
  const img = h("img", { alt: title });
  const link = h("a", { class: "figure-link" }, img);
  const figure = h("figure", { class: "figure wide", id: "group-figure" }, link, h("figcaption", {}, title));
  outcome.replaceChildren(
    h("section", { class: "card", "aria-labelledby": "population-h" },
      h("h2", { id: "population-h" }, "Population"),
      table("Per component: the population's median animal (θ scale, the reference condition's) with its 90 % "
        + "interval, and for a random component the spread between subjects on the population scale (logit of the "
        + "prior box, or log) with its 90 % profile-likelihood interval",
      ["Component", "Role", "Median", "90 % interval", "Spread", "Spread's 90 % interval", "Unit"], population,
      { id: "population", class: "params" }),
      r.log_likelihood != null
        ? h("p", { class: "muted small" }, `Restricted log-likelihood at the estimate: ${fmt(r.log_likelihood, 6)}.`) : null),
    h("section", { class: "card", "aria-labelledby": "effects-h" },
      h("h2", { id: "effects-h" }, "Condition effects"),
      effects.length
        ? table("Per effect: each condition's shift of the median (population scale) with its 90 % interval, the "
          + "median it implies (θ scale), and the likelihood-ratio test of no shift in any condition",
        ["Component", "Condition", "Shift", "90 % interval", "Median there", "Test of no shift"], effects,
        { id: "effects", class: "effects" })
        : h("p", { class: "muted", id: "effects" }, "None in this model.")),
    h("section", { class: "card", "aria-labelledby": "group-warnings-h" },
      h("h2", { id: "group-warnings-h" }, "Warnings"),
      warnings.length
        ? h("ul", { class: "warnings", id: "group-warnings" }, warnings.map((w) => h("li", {}, w)))
        : h("p", { class: "muted", id: "group-warnings" }, "None.")),
    h("section", { class: "card", "aria-labelledby": "subjects-h" },
      h("h2", { id: "subjects-h" }, "Subjects"),
      figure,
      subjects.length
        ? h("details", { class: "subjects" }, h("summary", {}, "Each subject's shrunk estimate (its own fit in brackets)"),
          table(null, ["Subject", ...(r.conditions?.some((c) => c !== null) ? ["Condition"] : []), ...names], subjects,
            { id: "group-subjects" }))
        : null));
  if (!group.links?.plot) return;
  try {
    const url = blobUrl(await api(group.links.plot, { as: "blob" }));
    if (mine !== generation) return;
    img.src = url;
    link.href = url;
    link.target = "_blank";
    link.rel = "noopener";
    link.setAttribute("aria-label", `${title} (opens the image)`);
  } catch (e) {
    if (mine === generation) figure.replaceChildren(notice("error", `The figure could not be loaded: ${problemText(e)}`));
  }
}

// ---------------------------------------------------------------- the full report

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
