// The operator console: wires the REST API and its live streams to the map, the feed and the pages.
import { api, ApiError, query, setToken, token } from "./api.js";
import { VEHICLE_ID } from "./dom.js";
import { Feed, lifecycleOf } from "./feed.js";
import { FleetMap } from "./map.js";
import { LiveStream } from "./stream.js";
import { AlertView, SilencesView, VehicleView } from "./views.js";

const MAX_ALERTS = 2000;
const MISSION_CONCURRENCY = 6;

// What the browser tests and `tod bench console` read (no effect on the page).
const probe = window.pcads = { drawnAt: {}, drawnMax: 0, received: [], errors: [], links: {} };
window.addEventListener("error", (e) => probe.errors.push(String(e.message || e)));
window.addEventListener("unhandledrejection", (e) => probe.errors.push(String(e.reason)));

const alerts = new Map();
const vehicles = new Map();
const missions = new Map();  // vid -> {mission_id, doc, busy, retryAt, tries}
const fresh = new Set();
const filters = { vehicle_id: "", kind: "", severity: "", status: "", lifecycle: "" };
const panel = document.getElementById("panel");
let view = null;

const map = new FleetMap(document.getElementById("map"), {
  onSelect: (vid) => { location.hash = `#/vehicles/${encodeURIComponent(vid)}`; },
  onDrawn: (n) => {
    if (n > probe.drawnMax) {
      for (let k = probe.drawnMax + 1; k <= n; k++) probe.drawnAt[k] = performance.now();
      probe.drawnMax = n;
    }
    document.getElementById("map-count").textContent = `${n} vehicle${n === 1 ? "" : "s"}`;
    document.getElementById("map-empty").hidden = n > 0;
  },
});

// -- alerts ---------------------------------------------------------------------------------------------------
function upsert(a) {
  if (!a || typeof a.id !== "string") return;
  const old = alerts.get(a.id);
  if (old && Date.parse(old.updated_at) > Date.parse(a.updated_at)
      && lifecycleOf(old).audit?.length >= lifecycleOf(a).audit?.length) return;  // a stale copy
  alerts.set(a.id, a);
  if (alerts.size > MAX_ALERTS + 200) {  // pruned in batches: the oldest updates go first
    const oldest = [...alerts.values()].sort((x, y) => Date.parse(x.updated_at) - Date.parse(y.updated_at));
    for (const x of oldest.slice(0, alerts.size - MAX_ALERTS)) alerts.delete(x.id);
  }
}

let feedTimer = null;
function refreshFeed() {  // coalesced: a burst of events renders once
  if (feedTimer) return;
  feedTimer = requestAnimationFrame(() => {
    feedTimer = null;
    if (view instanceof Feed) view.update(alerts, fresh);
    fresh.clear();
  });
}

function onAlert(a) {
  if (!a || typeof a.id !== "string") return;
  probe.received.push({ id: a.id, updated_at: a.updated_at, at_ms: Date.now() });
  if (probe.received.length > 1000) probe.received.splice(0, probe.received.length - 1000);
  upsert(a);
  fresh.add(a.id);
  refreshFeed();
  if (view instanceof AlertView) view.update(alerts.get(view.id));
}

let loadSeq = 0;
async function loadAlerts() {
  const seq = ++loadSeq;
  const params = { ...filters, limit: 100 };
  if (params.vehicle_id && !VEHICLE_ID.test(params.vehicle_id)) {
    if (view instanceof Feed) view.setNotice("A vehicle id is 1 to 64 letters, digits, '-' or '_'.");
    return;
  }
  try {
    const page = await api(`/api/v1/alerts${query(params)}`);
    if (seq !== loadSeq) return;
    for (const a of page.items || []) upsert(a);
    if (!feed.paged) feed.setCursor(page.next_cursor);
    if (view instanceof Feed) view.setNotice("");
  } catch (err) {
    if (seq !== loadSeq) return;
    if (view instanceof Feed) {
      const bad = err instanceof ApiError && err.status === 422 && err.problem && err.problem.errors;
      view.setNotice(bad ? `Filter refused: ${bad.map((e) => `${e.name} ${e.reason}`).join("; ")}`
        : `Alerts unavailable: ${err.message}`);
    }
  }
  refreshFeed();
}

const alertStream = new LiveStream({
  url: "/api/v1/alerts/stream", event: "alert", onData: onAlert, poll: loadAlerts, pollMs: 2000,
  onState: (st) => {
    setLink("alerts", st);
    if (st === "live") loadAlerts();  // what was stored before the stream opened
  },
});

// -- vehicles -------------------------------------------------------------------------------------------------
function onVehicles(items) {
  if (!Array.isArray(items)) return;
  vehicles.clear();
  for (const it of items) if (it && typeof it.vehicle_id === "string") vehicles.set(it.vehicle_id, it);
  map.updateVehicles([...vehicles.values()]);
  for (const it of vehicles.values()) wantMission(it);
  pumpMissions();
  if (view instanceof VehicleView) view.live(vehicles.get(view.vid));
}

const worst = (list) => ["critical", "warning", "info"].find((s) => list.some((a) => a.status === "firing" && a.severity === s)) || null;

async function pollVehicles() {
  const list = (await api("/api/v1/vehicles")).items || [];
  const out = [];
  let next = 0;
  const worker = async () => {
    while (next < list.length) {
      const v = list[next++];
      try {
        const st = await api(`/api/v1/vehicles/${encodeURIComponent(v.vehicle_id)}`);
        out.push({ ...st, severity: worst(st.latest_alerts || []), stale: false });
      } catch { /* gone meanwhile */ }
    }
  };
  await Promise.all(Array.from({ length: Math.min(6, list.length) }, worker));
  onVehicles(out);
}

const vehicleStream = new LiveStream({
  url: "/api/v1/vehicles/stream", event: "vehicles", onData: (d) => onVehicles(d && d.items), poll: pollVehicles,
  pollMs: 1500, dataTimeoutMs: 3000, onState: (st) => setLink("vehicles", st),
});

// -- missions (each vehicle's route, fetched once per mission id) ---------------------------------------------
function wantMission(it) {
  if (!it.mission_id) return;
  const m = missions.get(it.vehicle_id);
  if (m && (m.mission_id === it.mission_id || m.busy)) return;
  missions.set(it.vehicle_id, { mission_id: null, want: it.mission_id, doc: null, busy: false, retryAt: 0, tries: 0 });
}

let inFlight = 0;
function pumpMissions() {
  const now = Date.now();
  for (const [vid, m] of missions) {
    if (inFlight >= MISSION_CONCURRENCY) return;
    if (m.busy || m.mission_id === m.want || m.retryAt > now) continue;
    m.busy = true;
    inFlight++;
    api(`/api/v1/vehicles/${encodeURIComponent(vid)}/mission`).then((doc) => {
      m.doc = doc;
      m.mission_id = m.want;
      map.setMission(vid, doc);
    }).catch(() => {
      m.tries++;
      m.retryAt = Date.now() + Math.min(60000, 2000 * 2 ** m.tries);
    }).finally(() => {
      m.busy = false;
      inFlight--;
      pumpMissions();
    });
  }
}
setInterval(pumpMissions, 2000);

// -- token, toasts ----------------------------------------------------------------------------------------------
const dialog = document.getElementById("token-dialog");
const tokenInput = document.getElementById("token-input");
const tokenButton = document.getElementById("token-button");
let tokenWaiter = null;

function showTokenState() {
  const signed = Boolean(token());
  tokenButton.textContent = signed ? "Token set" : "Sign in";
  tokenButton.dataset.signed = signed ? "yes" : "no";
  tokenButton.setAttribute("aria-label", signed ? "Operator token set: change or forget it" : "Enter the operator token");
}

function askToken() {
  tokenInput.value = "";
  if (!dialog.open) dialog.showModal();
  tokenInput.focus();
  return new Promise((resolve) => { tokenWaiter = resolve; });
}

function settle(ok) {
  if (tokenWaiter) { tokenWaiter(ok); tokenWaiter = null; }
}

tokenButton.addEventListener("click", () => askToken());
document.getElementById("token-form").addEventListener("submit", () => {
  const v = tokenInput.value.trim();
  if (v) setToken(v);
  settle(Boolean(v));
});
document.getElementById("token-cancel").addEventListener("click", () => { dialog.close(); });
document.getElementById("token-forget").addEventListener("click", () => { setToken(""); dialog.close(); });
dialog.addEventListener("close", () => { settle(Boolean(token())); tokenButton.focus({ preventScroll: true }); });
document.addEventListener("pcads:token", showTokenState);
showTokenState();

const toastEl = document.getElementById("toast");
let toastTimer = null;
function toast(text, ok = false) {
  toastEl.textContent = text;
  toastEl.classList.toggle("ok", ok);
  toastEl.hidden = false;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => { toastEl.hidden = true; }, ok ? 2500 : 7000);
}

function failed(err) {
  if (err instanceof ApiError && (err.status === 401 || err.status === 403)) {
    toast(`${err.status === 401 ? "Token missing or wrong" : "Token refused"}: ${err.message}`);
    if (err.status === 401) setToken("");
  } else if (err instanceof ApiError && err.status === 404) {
    toast(`Not found: ${err.message}`);
  } else {
    toast(`Failed: ${err && err.message ? err.message : err}`);
  }
}

// -- stream status ------------------------------------------------------------------------------------------------
const LINK_TEXT = { live: "live", connecting: "connecting…", reconnecting: "reconnecting…", polling: "polling (no stream)", down: "down" };
function setLink(which, st) {
  probe.links[which] = st;
  const el = document.getElementById(`link-${which}`);
  el.dataset.state = st;
  el.textContent = `${which}: ${LINK_TEXT[st] || st}`;
}

// -- routing ------------------------------------------------------------------------------------------------------
const ctx = {
  alerts, map, upsert, toast, failed, askToken,
  missionDoc: (vid) => (missions.get(vid) || {}).doc || null,
  filterVehicle: (vid) => { for (const k of Object.keys(filters)) filters[k] = ""; filters.vehicle_id = vid; },
};
const feed = new Feed({
  filters, vehicles,
  onFilter: () => { feed.paged = false; feed.limit = 200; loadAlerts(); refreshFeed(); },
  onOlder: async (cursor) => {  // the next (older) page of the current filters
    try {
      const page = await api(`/api/v1/alerts${query({ ...filters, cursor, limit: 100 })}`);
      for (const a of page.items || []) upsert(a);
      feed.paged = true;
      feed.setCursor(page.next_cursor);
    } catch (err) { failed(err); }
    refreshFeed();
  },
});

let lastFeedFocus = null;
function route() {
  const hash = location.hash || "#/";
  const [path, q] = hash.slice(1).split("?");
  const parts = path.split("/").filter(Boolean).map(decodeURIComponent);
  if (view && view.leave) view.leave();
  if (view instanceof Feed && document.activeElement && panel.contains(document.activeElement)) {
    lastFeedFocus = document.activeElement.closest("li[data-id]")?.dataset.id || null;
  }
  let nav = "feed";
  if (parts[0] === "alerts" && parts[1]) {
    view = new AlertView(ctx, parts[1]);
  } else if (parts[0] === "vehicles" && parts[1] && VEHICLE_ID.test(parts[1])) {
    view = new VehicleView(ctx, parts[1]);
  } else if (parts[0] === "silences") {
    view = new SilencesView(ctx, new URLSearchParams(q || ""));
    nav = "silences";
  } else {
    view = feed;
    map.select(null);
  }
  for (const a of document.querySelectorAll("[data-nav]")) {
    if (a.dataset.nav === nav) a.setAttribute("aria-current", "page"); else a.removeAttribute("aria-current");
  }
  const done = view === feed ? (feed.render(panel, alerts), Promise.resolve()) : view.render(panel);
  Promise.resolve(done).then(() => {
    if (!routed) return;
    const row = view === feed && lastFeedFocus ? panel.querySelector(`li[data-id="${CSS.escape(lastFeedFocus)}"] a`) : null;
    (row || panel.querySelector("h2") || panel).focus({ preventScroll: false });
  });
  if (view === feed) loadAlerts();
}
let routed = false;
window.addEventListener("hashchange", () => { routed = true; route(); });
document.addEventListener("keydown", (e) => {
  if (e.key !== "Escape" || dialog.open || e.defaultPrevented) return;
  if (view !== feed) { e.preventDefault(); location.hash = "#/"; }
});
document.getElementById("zoom-in").addEventListener("click", () => map.zoom(0.8));
document.getElementById("zoom-out").addEventListener("click", () => map.zoom(1.25));
document.getElementById("zoom-fit").addEventListener("click", () => map.fit());

route();
vehicleStream.start();
alertStream.start();
