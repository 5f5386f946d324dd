// Shared helpers of the exoassist pages: the API client, the status strip, messages.
"use strict";

// fetch the API; JSON in and out (the server takes JSON bodies only). On 401 (a server
// bound beyond loopback, not logged in yet) go to the login page, which comes back here.
// Throws Error(message) on any other failure.
async function api(method, path, body) {
  const headers = {};
  let payload;
  if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    payload = JSON.stringify(body);
  }
  const res = await fetch(path, { method, headers, body: payload, credentials: "same-origin" });
  if (res.status === 401 && path !== "/api/login") {
    location.assign("/static/login.html?ended=1&next=" + encodeURIComponent(location.pathname + location.search));
    throw new Error("401: log in first");
  }
  if (res.status === 204) return null;
  const isJson = (res.headers.get("content-type") || "").includes("json");
  const data = isJson ? await res.json() : await res.text();
  if (!res.ok) {
    const detail = isJson && data && data.detail ? data.detail : String(data);
    const err = new Error(`${res.status}: ${detail}`);
    err.status = res.status;
    err.detail = detail;
    throw err;
  }
  return data;
}

function say(text, kind) {
  const el = document.getElementById("message");
  if (!el) return;
  el.textContent = text || "";
  el.className = kind || "info";
}

// run an action, report its error on the page instead of losing it
async function attempt(action, okText) {
  try {
    const out = await action();
    if (okText) say(okText, "info");
    return out;
  } catch (err) {
    say(err.message, "error");
    return undefined;
  }
}

function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "onclick") node.addEventListener("click", v);
    else if (k === "class") node.className = v;
    else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c instanceof Node ? c : document.createTextNode(String(c ?? "")));
  return node;
}

function fmt(x, digits = 1) {
  return x === null || x === undefined || Number.isNaN(x) ? "–" : Number(x).toFixed(digits);
}

function when(iso) {
  return iso ? new Date(iso).toLocaleString() : "–";
}

// The pages of the clinic, in the order of the navigation every page shows.
const PAGES = [
  ["index.html", "Live"],
  ["subjects.html", "Subjects & presets"],
  ["session.html", "Session"],
  ["trials.html", "Trials"],
  ["/docs", "API"],
];

// The status strip every page has, built into its <header>: the navigation (this page
// marked), mode, enable, emergency stop (also the Esc key); and a red banner with a
// restart button while the control process is down (503).
function statusStrip() {
  const here = location.pathname.split("/").pop() || "index.html";
  const nav = el("nav", {}, ...PAGES.map(([href, label]) =>
    el("a", href === here ? { href, class: "here" } : { href }, label)));
  const mode = el("span", { id: "mode" }, "…");
  document.querySelector("header").replaceChildren(
    el("h1", {}, "exoassist"), nav, el("span", { class: "spacer" }), mode,
    el("button", { id: "enable", class: "ok" }, "Enable"),
    el("button", { id: "estop", class: "estop", title: "zero torque, assistance off (Esc)" },
      "EMERGENCY STOP"),
    el("button", { id: "logout", hidden: "", title: "end this browser's session (both ports)" },
      "Log out"));
  const banner = el("div", { id: "control-down", class: "banner", role: "alert" });
  const reason = el("span", {});
  const restart = el("button", { id: "restart", class: "ok" }, "Restart control process");
  banner.append(el("strong", {}, "CONTROL PROCESS STOPPED: "), reason, " ", restart);
  banner.hidden = true;
  document.querySelector("header").after(banner);
  let shownRecError = null;
  let toldCrash = false;
  async function refresh() {
    try {
      const s = await api("GET", "/api/state");
      mode.textContent = s.mode.toUpperCase();
      mode.className = s.mode;
      mode.title = (s.faults || []).join("; ");
      banner.hidden = true;
      if (s.recording_error && s.recording_error !== shownRecError) {
        say("Recording stopped, what was written is kept: " + s.recording_error, "error");
      }
      shownRecError = s.recording_error;
      if (s.after_crash && !toldCrash) {
        toldCrash = true;
        say("Restarted after a crash: " + s.after_crash + ".", "error");
      }
    } catch (err) {
      if (err.status === 503) {  // the server answers, the control process does not
        mode.textContent = "CONTROL DOWN";
        mode.className = "fault";
        mode.title = err.detail;
        reason.textContent = err.detail;
        banner.hidden = false;
      } else {
        mode.textContent = "OFFLINE";
        mode.className = "fault";
      }
    }
  }
  restart.addEventListener("click", () => attempt(() => api("POST", "/api/control/restart"),
    "Control process restarted: assistance is off until switched on").then(refresh));
  const estop = () => attempt(() => api("POST", "/api/estop"), "Emergency stop: zero torque, assistance off").then(refresh);
  document.getElementById("estop").addEventListener("click", estop);
  document.getElementById("enable").addEventListener("click",
    () => attempt(() => api("POST", "/api/enable"), "Drives enabled").then(refresh));
  document.addEventListener("keydown", (ev) => { if (ev.key === "Escape") estop(); });
  const logout = document.getElementById("logout");
  api("GET", "/api/health").then((h) => { logout.hidden = !h.auth_required; }).catch(() => {});
  logout.addEventListener("click", () => attempt(async () => {
    await api("POST", "/api/logout");
    location.assign("/static/login.html?next=" + encodeURIComponent(location.pathname));
  }, "Logged out"));
  refresh();
  setInterval(refresh, 1000);
}

// A trial's session summary as the API words it (`summary_view`, app/summary_view.py):
// the figures of the session as a whole in rows of their own, then the per-leg figures
// in a right and a left column. `big`: the session view's type, readable across a room.
function summaryTable(view, big) {
  const t = el("table", { class: "kv summary" + (big ? " big" : "") });
  const hint = (r) => (r.hint ? { title: r.hint } : {});
  for (const r of view.session) {
    t.append(el("tr", hint(r), el("td", {}, r.label), el("td", { class: "value", colspan: "2" }, r.value)));
  }
  t.append(el("tr", { class: "legs" }, el("td", {}, ""), el("th", {}, "Right"), el("th", {}, "Left")));
  for (const r of view.legs) {
    t.append(el("tr", hint(r), el("td", {}, r.label), el("td", { class: "value" }, r.right),
      el("td", { class: "value" }, r.left)));
  }
  return t;
}
