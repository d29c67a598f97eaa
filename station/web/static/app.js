// The bench display: live state over server-sent events, the latest change, history, actions.
// The 3D view lives in viewer.js and is imported only when its tab opens, so a browser
// without WebGL (or without three.js installed) still gets everything else.

const $ = (id) => document.getElementById(id);
const page = {
  csrf: null,
  state: null,
  versions: [],
  head: null,
  shown: null,        // id of the version whose detail is on screen
  follow: true,       // show each new version as it is committed
  detail: null,
  viewer: null,       // the 3D viewer once started, or an Error why it could not
  lastCommitted: null,
  part: null,         // the part whose history is shown: this station's current part
  stationFilter: "",  // "" for every station
  nextBefore: null,   // id to ask for the next (older) page, null when all are loaded
  total: 0,
};

const STATE_LABELS = {
  starting: "starting", idle: "ready", capturing: "scanning", registering: "registering",
  detecting: "finding changes", reflecting: "updating model", rendering: "drawing the change",
  committing: "saving",
  error: "error", "scanner-missing": "scanner missing", stopping: "stopping", offline: "offline",
};

// ---- small helpers -----------------------------------------------------------------

function fmt(value, digits = 3) {
  if (value === null || value === undefined || Number.isNaN(value)) return "–";
  const abs = Math.abs(value);
  if (abs !== 0 && (abs < 1e-3 || abs >= 1e5)) return value.toExponential(2);
  return Number(value.toPrecision(digits)).toString();
}

function unitPow(units, pow) {
  if (!units) return "";
  return pow === 1 ? ` ${units}` : ` ${units}${pow === 2 ? "²" : "³"}`;
}

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (key === "class") node.className = value;
    else if (key === "dataset") Object.assign(node.dataset, value);
    else if (key === "vars") for (const [name, v] of Object.entries(value)) node.style.setProperty(name, v);
    else if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
    else node.setAttribute(key, value);
  }
  for (const child of children) {
    if (child !== null && child !== undefined) node.append(child);
  }
  return node;
}

function showMessage(text, kind = "error") {
  const box = $("message");
  box.textContent = text;
  box.dataset.kind = kind;
  box.hidden = false;
  clearTimeout(showMessage.timer);
  showMessage.timer = setTimeout(() => { box.hidden = true; }, kind === "error" ? 12000 : 5000);
}

async function api(path, options = {}) {
  const response = await fetch(path, { credentials: "same-origin", ...options });
  const type = response.headers.get("Content-Type") || "";
  const body = type.startsWith("application/json") ? await response.json() : null;
  if (!response.ok) throw new Error(body && body.error ? body.error : `${response.status} ${response.statusText}`);
  return body;
}

async function action(path, payload = {}) {
  if (!page.csrf) page.csrf = (await api("/api/session")).csrf;
  return api(path, {
    method: "POST",
    headers: { "Content-Type": "application/json", "X-Station-CSRF": page.csrf },
    body: JSON.stringify(payload),
  });
}

// ---- live state ----------------------------------------------------------------------

// "detect 2.1 s · done: capture 3.0 s, register 0.8 s" from the state's timings (station.timings).
function stageTimes(timings) {
  if (!timings) return "";
  const done = Object.entries(timings.done_s || {}).map(([k, s]) => `${k} ${fmt(s, 2)} s`).join(", ");
  const now = timings.stage && timings.started_at_s ? `${timings.stage} ${fmt(Date.now() / 1000 - timings.started_at_s, 2)} s` : "";
  return [now, done && `${timings.stage ? "done: " : "last scan: "}${done}`].filter(Boolean).join(" · ");
}

function renderState(state) {
  page.state = state;
  const bar = $("status-bar");
  bar.dataset.state = state.state;
  $("state-pill").textContent = STATE_LABELS[state.state] || state.state;
  $("status-text").textContent = state.status || "";
  const progress = state.progress;
  $("progress").hidden = !(progress && progress.total);
  if (progress && progress.total) {
    $("progress-bar").style.width = `${(100 * progress.done) / progress.total}%`;
    $("progress-text").textContent = `view ${progress.done} of ${progress.total}`;
  }
  const scanner = state.scanner || {};
  const sh = $("scanner-health");
  if (scanner.connected) {
    const id = scanner.identity || {};
    sh.textContent = `scanner: ok${id.model ? ` (${id.model})` : ""}`;
    sh.className = "health-item ok";
    sh.title = id.serial ? `serial ${id.serial}, firmware ${id.firmware || "?"}` : "";
  } else {
    sh.textContent = `scanner: missing${scanner.problem ? ` — ${scanner.problem}` : ""}`;
    sh.className = "health-item bad";
  }
  const triggers = state.triggers || [];
  const th = $("trigger-health");
  th.hidden = triggers.length === 0;
  th.replaceChildren(...triggers.map((t) => el("span", { class: `trigger ${t.ok ? "ok" : "bad"}` },
    `${t.type === "pedal" ? "pedal" : t.name}: ${t.ok ? "ok" : (t.problem || t.status)}`)));
  const busy = ["capturing", "registering", "detecting", "reflecting", "rendering", "committing"].includes(state.state);
  $("stage-times").textContent = stageTimes(state.timings);
  $("scan-now").disabled = busy || !scanner.connected || state.state === "offline";
  $("scan-now").textContent = busy ? (state.queued ? "Scan queued" : "Scanning…") : "Scan now";
  if (state.event === "scan:failed" && state.last_error) showMessage(`Scan failed: ${state.last_error}`);
  if (state.event === "trigger:refused" && state.last_error) showMessage(state.last_error);
  // Head moved while this scan ran (another station, a check-out): the version is a branch.
  if (state.event === "scan:committed" && state.branch) showMessage(state.branch, "info");
  // A commit or a check-out changes the history: fetch it again.
  const committed = state.last_version;
  if ((committed !== null && committed !== page.lastCommitted) || state.head !== page.head) {
    page.lastCommitted = committed;
    refreshParts(); // the picker shows each part's number of versions
    refreshHistory(committed !== null && page.follow ? committed : null);
  }
}

function connectEvents() {
  const source = new EventSource("/api/events");
  source.addEventListener("state", (event) => {
    $("live").textContent = "live: on";
    $("live").className = "health-item ok";
    renderState(JSON.parse(event.data));
  });
  source.onerror = () => {
    $("live").textContent = "live: reconnecting";
    $("live").className = "health-item bad";
  };
}

// ---- history ---------------------------------------------------------------------------

function versionsUrl(before = null) {
  const query = new URLSearchParams();
  if (page.part) query.set("part", page.part);
  if (page.stationFilter) query.set("station", page.stationFilter);
  if (before !== null) query.set("before", String(before));
  const text = query.toString();
  return `/api/versions${text ? `?${text}` : ""}`;
}

function takePage(data, older) {
  page.versions = older ? [...data.versions, ...page.versions] : data.versions;
  page.head = data.head;
  page.part = data.part;
  page.total = data.total;
  page.nextBefore = data.next_before;
  $("older").hidden = page.nextBefore === null;
  $("history-count").textContent = `${page.versions.length} of ${page.total} versions of ${page.part}`;
}

async function refreshParts() {
  let data;
  try {
    data = await api("/api/parts");
  } catch (err) {
    showMessage(`Cannot read the parts: ${err.message}`);
    return;
  }
  page.part = data.current;
  $("station-name").textContent = `station: ${data.station}`;
  $("part-picker").replaceChildren(...data.parts.map((p) =>
    el("option", { value: p.name, ...(p.name === data.current ? { selected: "" } : {}) },
      `${p.name} (${p.versions})`)));
  const filter = $("station-filter");
  filter.replaceChildren(el("option", { value: "" }, "all stations"), ...data.stations.map((name) =>
    el("option", { value: name, ...(name === page.stationFilter ? { selected: "" } : {}) }, name)));
}

async function usePart(name) {
  try {
    await action("/api/part", { part: name });
    page.part = name;
    page.shown = null;
    showMessage(`Next scans belong to part ${name}`, "info");
    await refreshParts();
    await refreshHistory();
  } catch (err) {
    showMessage(`Part not changed: ${err.message}`);
  }
}

async function showOlder() {
  if (page.nextBefore === null) return;
  try {
    takePage(await api(versionsUrl(page.nextBefore)), true);
  } catch (err) {
    showMessage(`Cannot read older versions: ${err.message}`);
    return;
  }
  renderTree();
}

async function refreshHistory(showId = null) {
  let data;
  try {
    data = await api(versionsUrl());
  } catch (err) {
    showMessage(`Cannot read the history: ${err.message}`);
    return;
  }
  takePage(data, false);
  renderTree();
  $("no-versions").hidden = page.versions.length > 0;
  $("change").hidden = page.versions.length === 0;
  const target = showId ?? page.shown ?? page.head ?? (page.versions.at(-1) || {}).id;
  if (target !== undefined && target !== null) await showVersion(target);
}

// Depth-first order: a version's first child continues its line, later children are branches.
// A version whose parent is on a page not loaded yet starts a line of its own.
function treeRows() {
  const byParent = new Map();
  const loaded = new Set(page.versions.map((v) => v.id));
  for (const v of page.versions) {
    const key = v.parent !== null && loaded.has(v.parent) ? v.parent : "root";
    if (!byParent.has(key)) byParent.set(key, []);
    byParent.get(key).push(v);
  }
  const rows = [];
  const walk = (v, depth, branch) => {
    rows.push({ v, depth, branch });
    const kids = byParent.get(v.id) || [];
    kids.forEach((kid, i) => walk(kid, depth + (i > 0 ? 1 : 0), i > 0));
  };
  (byParent.get("root") || []).forEach((root, i) => walk(root, i, i > 0 && root.parent === null));
  return rows.reverse(); // newest at the top, where the eye lands
}

function regionSummary(v) {
  if (!v.regions.length) {
    if (v.parent !== null) return "no change";
    return v.has.labels ? "first version: no change from the starting model" : "first version";
  }
  const removed = v.regions.filter((r) => r.kind === "removed").length;
  const added = v.regions.length - removed;
  const parts = [];
  if (removed) parts.push(`${removed} removed (${fmt(v.removed_volume)}${unitPow(v.units, 3)})`);
  if (added) parts.push(`${added} added (${fmt(v.added_volume)}${unitPow(v.units, 3)})`);
  return parts.join(", ");
}

function renderTree() {
  const items = treeRows().map(({ v, depth, branch }) => {
    const date = new Date(v.created);
    const when = date.toLocaleString([], { dateStyle: "short", timeStyle: "short" });
    const links = Object.entries(v.downloads).map(([what, href]) =>
      el("a", { class: "download", href, download: "" }, what === "model" ? `model ${v.model_format.toUpperCase()}` :
        what === "scan" ? "scan PLY" : what.replace("model.", "model ").toUpperCase().replace("MODEL", "model")));
    return el("li", { class: `tree-row${v.is_head ? " head" : ""}${v.id === page.shown ? " shown" : ""}`,
                      dataset: { version: v.id, depth }, vars: { "--depth": depth } },
      el("img", { class: "thumb", src: `/api/versions/${v.id}/thumb.png`, alt: `version ${v.id}`, loading: "lazy" }),
      el("div", { class: "tree-text" },
        el("div", { class: "tree-title" }, `v${v.id}`,
          v.is_head ? el("span", { class: "badge head" }, "HEAD") : null,
          branch ? el("span", { class: "badge branch" }, `branch from v${v.parent}`) : null,
          v.ambiguous ? el("span", { class: "badge warn" }, "ambiguous") : null),
        el("div", { class: "tree-sub" }, `${when} · ${v.station || "?"} · ${v.trigger} · ${regionSummary(v)}`),
        el("div", { class: "tree-links" }, ...links)),
      el("div", { class: "tree-actions" },
        el("button", { type: "button", class: "action", onclick: () => { page.follow = false; showVersion(v.id); selectTab("change"); } }, "Show"),
        v.is_head ? null : el("button", { type: "button", class: "action undo", onclick: () => checkout(v.id) }, "Check out")));
  });
  $("tree").replaceChildren(...items);
}

async function checkout(id) {
  try {
    const result = await action("/api/checkout", { version: id });
    const note = result.branches_beside.length ? ` — the next scan starts a branch beside v${result.branches_beside.join(", v")}` : "";
    showMessage(`Head is now v${result.head}${note}`, "info");
    await refreshHistory(result.head);
  } catch (err) {
    showMessage(`Check-out refused: ${err.message}`);
  }
}

async function scanNow() {
  try {
    const result = await action("/api/scan");
    page.follow = true;
    showMessage(result.queued ? "Scan queued: it starts when this one ends" : "Scan started", "info");
  } catch (err) {
    showMessage(`Scan refused: ${err.message}`);
  }
}

// ---- one version's change --------------------------------------------------------------

async function showVersion(id) {
  let detail;
  try {
    detail = await api(`/api/versions/${id}`);
  } catch (err) {
    showMessage(`Cannot show version ${id}: ${err.message}`);
    return;
  }
  page.shown = id;
  page.detail = detail;
  const title = `Version ${detail.id}${detail.parent ? ` (compared with v${detail.parent})` : ""}` +
    `${detail.is_head ? " · head" : ""} · ${new Date(detail.created).toLocaleString([], { dateStyle: "medium", timeStyle: "short" })}`;
  $("version-title").textContent = title;
  for (const row of document.querySelectorAll(".tree-row")) row.classList.toggle("shown", Number(row.dataset.version) === id);
  const map = $("deviation-img");
  map.src = `/api/versions/${id}/deviation.png`;
  map.dataset.version = id;
  $("fallback-img").src = map.src;
  const hist = $("histogram-img");
  hist.hidden = !detail.has.labels;
  if (detail.has.labels) hist.src = `/api/versions/${id}/histogram.png`;
  $("ambiguity").hidden = !detail.ambiguous;
  const u = detail.units;
  const quality = [
    ["RMSE", detail.rmse === null ? "–" : `${fmt(detail.rmse)}${unitPow(u, 1)}`],
    ["fitness", detail.fitness === null ? "–" : `${fmt(100 * detail.fitness, 3)} %`],
    ["detection limit", detail.level_of_detection === null ? "–" : `${fmt(detail.level_of_detection)}${unitPow(u, 1)}`],
    ["points", detail.points.toLocaleString()],
    ["trigger", detail.trigger],
    ["scanner", [detail.device.model || detail.device.driver, detail.device.serial].filter(Boolean).join(" · ") || "–"],
  ];
  const summary = detail.summary || {};
  if (summary.timings_s) {
    quality.push(["stage times", Object.entries(summary.timings_s).map(([k, s]) => `${k} ${fmt(s, 2)} s`).join(", ")]);
    if (summary.cycle_s !== undefined) quality.push(["cycle", `${fmt(summary.cycle_s, 3)} s`]);
  }
  if (summary.peak_memory_mb !== undefined) quality.push(["peak memory", `${fmt(summary.peak_memory_mb, 4)} MiB`]);
  $("quality").replaceChildren(...quality.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]));
  const body = $("regions").querySelector("tbody");
  body.replaceChildren(...detail.regions.map((r) => el("tr", { class: r.kind, dataset: { region: r.id } },
    el("td", {}, String(r.id)), el("td", { class: "kind" }, r.kind),
    el("td", {}, `${fmt(r.volume)}${unitPow(u, 3)}`), el("td", {}, `${fmt(r.max_depth)}${unitPow(u, 1)}`),
    el("td", {}, `${fmt(r.area)}${unitPow(u, 2)}`))));
  $("regions").hidden = detail.regions.length === 0;
  $("no-regions").hidden = detail.regions.length > 0;
  $("no-regions").textContent = detail.parent === null && !detail.has.labels
    ? "First version: nothing to compare with yet." : "No change found.";
  $("downloads").replaceChildren(...Object.entries(detail.downloads).map(([what, href]) =>
    el("a", { class: "download big", href, download: "" },
      what === "scan" ? "Download scan (PLY)" : what === "model" ? `Download model (${detail.model_format.toUpperCase()})`
        : `Download model (${what.split(".")[1].toUpperCase()})`)),
    detail.is_head ? "" : el("button", { type: "button", class: "action undo", onclick: () => checkout(detail.id) }, `Check out v${detail.id}`));
  if (page.viewer && !(page.viewer instanceof Error) && !$("tab-view3d").hidden) page.viewer.show(detail);
}

// ---- the 3D view (optional) ------------------------------------------------------------

function webglProblem() {
  try {
    const canvas = document.createElement("canvas");
    if (canvas.getContext("webgl2") || canvas.getContext("webgl")) return null;
    return "this browser has no WebGL";
  } catch (err) {
    return `WebGL failed: ${err.message}`;
  }
}

function fallback3d(reason) {
  $("viewer").hidden = true;
  $("pick").hidden = true; // its instructions are for the 3D view
  $("viewer-fallback").hidden = false;
  $("fallback-reason").textContent = `3D view unavailable (${reason}). The deviation map:`;
  document.body.dataset.viewer = "fallback";
}

async function open3d() {
  if (page.viewer === null) {
    const problem = webglProblem();
    if (problem) {
      page.viewer = new Error(problem);
    } else {
      try {
        const { Viewer } = await import("/viewer.js");
        page.viewer = new Viewer($("viewer"), showPick);
        window.stationViewer = page.viewer; // for the end-to-end test's clicks
        document.body.dataset.viewer = "3d";
      } catch (err) {
        page.viewer = err instanceof Error ? err : new Error(String(err));
      }
    }
  }
  if (page.viewer instanceof Error) {
    fallback3d(page.viewer.message);
    return;
  }
  if (page.detail) {
    try {
      await page.viewer.show(page.detail);
    } catch (err) {
      page.viewer.dispose();
      page.viewer = err instanceof Error ? err : new Error(String(err));
      fallback3d(page.viewer.message);
    }
  }
}

function showPick(regionId) {
  const detail = page.detail;
  const facts = $("pick-facts");
  const region = detail && detail.regions.find((r) => r.id === regionId);
  if (!region) {
    facts.replaceChildren(el("dt", {}, "picked"), el("dd", {}, "unchanged surface"));
    return;
  }
  const u = detail.units;
  facts.replaceChildren(...[
    ["region", `#${region.id} ${region.kind}`], ["volume", `${fmt(region.volume)}${unitPow(u, 3)}`],
    ["depth", `${fmt(region.max_depth)}${unitPow(u, 1)}`], ["area", `${fmt(region.area)}${unitPow(u, 2)}`],
    ["points", String(region.points)],
  ].flatMap(([k, v]) => [el("dt", {}, k), el("dd", { class: k === "region" ? region.kind : "" }, v)]));
  $("pick").dataset.region = region.id;
}

// ---- tabs and start-up -----------------------------------------------------------------

function selectTab(name) {
  for (const tab of document.querySelectorAll(".tab")) tab.setAttribute("aria-selected", String(tab.dataset.tab === name));
  for (const panel of document.querySelectorAll(".tab-panel")) panel.hidden = panel.id !== `tab-${name}`;
  if (name === "view3d") open3d();
}

function start() {
  for (const tab of document.querySelectorAll(".tab")) tab.addEventListener("click", () => selectTab(tab.dataset.tab));
  $("scan-now").addEventListener("click", scanNow);
  $("show-model").addEventListener("change", (event) => {
    if (page.viewer && !(page.viewer instanceof Error)) page.viewer.setModelVisible(event.target.checked);
  });
  $("deviation-img").addEventListener("error", (event) => { event.target.alt = "no deviation map for this version"; });
  api("/api/session").then((s) => { page.csrf = s.csrf; }).catch((err) => showMessage(err.message));
  $("part-picker").addEventListener("change", (event) => usePart(event.target.value));
  $("station-filter").addEventListener("change", (event) => {
    page.stationFilter = event.target.value;
    refreshHistory();
  });
  $("older").addEventListener("click", showOlder);
  refreshParts().then(() => refreshHistory());
  connectEvents();
}

start();
