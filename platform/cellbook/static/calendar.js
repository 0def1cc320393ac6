// The cell calendar: reads the service's JSON API with the user (and token) typed into the page, as the
// CLI does with --user/--token, so the page has the same rights and every refusal is the service's own.
// Data is put into the page with textContent only: names and notes come from other users.
"use strict";

const $ = (id) => document.getElementById(id);
const STORE = "ablations-cell-who";
let me = null;
let requested = 0;  // loads asked for; only the latest one renders, so an old answer never overwrites a newer

// who this tab acts as: per tab (sessionStorage), so an operator's tab and a user's stay apart; the last
// user name (never the token) is kept to prefill a new tab
function who() {
  const saved = JSON.parse(sessionStorage.getItem(STORE) || "{}");
  return { user: saved.user || "", token: saved.token || "" };
}

// One request; resolves to the payload, or throws an Error carrying the service's status, reason and field.
async function api(method, path, body) {
  const { user, token } = who();
  const headers = { "X-Cell-User": user };
  if (token) headers["Authorization"] = "Bearer " + token;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const resp = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  const payload = await resp.json().catch(() => ({ error: "http", message: resp.statusText }));
  if (!resp.ok) {
    const err = new Error(payload.message || payload.error);
    Object.assign(err, { status: resp.status, reason: payload.error, field: payload.field });
    throw err;
  }
  return payload;
}

// prompt: what the message asks of the user ("who": a name), so the load that answers it replaces it
function say(kind, text, err, prompt = "") {
  const m = $("message");
  m.dataset.kind = kind;
  m.dataset.prompt = prompt;
  m.dataset.status = err ? String(err.status) : "";
  m.dataset.field = err && err.field ? err.field : "";
  m.textContent = text;
  // which message this is and the last load asked for before it: a load numbered above shows its effect
  m.dataset.said = String(Number(m.dataset.said || 0) + 1);
  m.dataset.saidAt = String(requested);
}

function refused(what, err) {
  if (err.status === undefined) { say("error", `${what} failed: ${err.message}`, null); return; }  // not the service's
  const field = err.field ? ` (field ${err.field})` : "";
  say("error", `${what} refused, HTTP ${err.status} ${err.reason}${field}: ${err.message}`, err);
}

// datetime-local values are the browser's local time; the API takes ISO 8601 with a zone (sent as UTC)
function isoFromLocal(value) {
  if (!value) return "";
  const d = new Date(value);
  return isNaN(d) ? value : d.toISOString();
}

function shown(iso) {
  const d = new Date(iso);
  return d.toLocaleString(undefined, { year: "numeric", month: "short", day: "numeric", weekday: "short",
                                       hour: "2-digit", minute: "2-digit", timeZoneName: "short" });
}

function el(tag, text, attrs) {
  const e = document.createElement(tag);
  if (text !== undefined && text !== null) e.textContent = String(text);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  return e;
}

function cancelButton(b) {
  const btn = el("button", "Cancel", { type: "button", "data-cancel": b.id });
  btn.addEventListener("click", async () => {
    if (btn.dataset.armed !== "1") {  // two clicks: a stray one does not give the slot away
      btn.dataset.armed = "1";
      btn.textContent = "Really cancel?";
      return;
    }
    try {
      await api("POST", `/bookings/${b.id}/cancel`, { reason: "cancelled on the calendar page" });
      say("ok", `booking ${b.id} cancelled`);
    } catch (err) { refused(`cancelling booking ${b.id}`, err); }
    await load();
  });
  return btn;
}

// a budget or progress is the study step's own counts: shown as they are named ("picks 400, epochs 2")
function counts(named) {
  const entries = Object.entries(named || {});
  return entries.length ? entries.map(([k, v]) => `${k} ${v}`).join(", ") : "-";
}

function bookingTable(rows) {
  const table = el("table");
  const head = table.createTHead().insertRow();
  for (const h of ["#", "from", "to", "whose", "study", "models", "state", "done", "budget", "note", ""]) head.append(el("th", h));
  const body = table.createTBody();
  for (const b of rows) {
    const tr = body.insertRow();
    tr.className = `state-${b.state}` + (me && b.owner === me.user ? " mine" : "");
    tr.dataset.bookingId = b.id; tr.dataset.owner = b.owner; tr.dataset.state = b.state;
    for (const v of [b.id, shown(b.start), shown(b.end), b.owner, b.study, b.models.join(" "), b.state,
                     counts(b.progress), counts(b.budget), b.note]) {
      tr.append(el("td", v));
    }
    const actions = tr.insertCell();
    const mayCancel = me && (me.operator || b.owner === me.user);
    if (mayCancel && (b.state === "booked" || b.state === "interrupted")) actions.append(cancelButton(b));
  }
  return table;
}

function render(windows, bookings) {
  const cal = $("calendar");
  cal.replaceChildren();
  const showCancelled = $("show-cancelled").checked;
  const visible = bookings.filter((b) => showCancelled || b.state !== "cancelled")
    .sort((a, b) => a.start.localeCompare(b.start));
  const placed = new Set();
  for (const w of [...windows].sort((a, b) => a.start.localeCompare(b.start))) {
    const inside = visible.filter((b) => new Date(b.start) >= new Date(w.start) && new Date(b.end) <= new Date(w.end));
    inside.forEach((b) => placed.add(b.id));
    const sec = el("section", null, { class: "window", "data-window-id": w.id });
    sec.append(el("h2", `Window ${w.id}: ${shown(w.start)} to ${shown(w.end)}`));
    sec.append(el("p", `opened by ${w.opened_by}${w.note ? ": " + w.note : ""}`, { class: "muted" }));
    sec.append(inside.length ? bookingTable(inside) : el("p", "no bookings yet", { class: "muted" }));
    cal.append(sec);
  }
  const rest = visible.filter((b) => !placed.has(b.id));  // e.g. in a window since closed
  if (rest.length) { cal.append(el("h2", "Other bookings")); cal.append(bookingTable(rest)); }
  if (!windows.length && !rest.length) cal.append(el("p", "No windows are open: an operator opens them.", { class: "muted" }));
}

async function load() {
  const number = ++requested;
  document.body.dataset.state = "loading";
  try {
    if (!who().user) { say("error", "say who you are: type your user name and press Use", null, "who"); return; }
    const [mine, status, windows, bookings] = await Promise.all(
      [api("GET", "/me"), api("GET", "/status"), api("GET", "/windows"), api("GET", "/bookings")]);
    if (number !== requested) return;  // a newer load is under way: it renders
    me = mine;
    $("me").textContent = `signed in as ${me.user}${me.operator ? " (operator)" : ""}`;
    if ($("message").dataset.prompt === "who") say("ok", $("me").textContent);  // the prompt is answered
    $("operator").hidden = !me.operator;
    const active = status.active ? `booking ${status.active.id} of ${status.active.owner} is in its slot` : "no slot now";
    const cell = status.cell || {};
    const busy = cell.busy ? `busy (${cell.busy.motion})` : "idle";
    $("cell-status").textContent = `Cell: ${busy}; ${active}` + (cell.fault ? `; latched fault: ${cell.fault.kind}: ${cell.fault.message}` : "");
    const select = $("study"), chosen = select.value;
    select.replaceChildren(...status.studies.map((s) => el("option", s, { value: s })));
    if (chosen) select.value = chosen;
    render(windows, bookings);
  } catch (err) {
    if (number === requested) refused("reading the calendar", err);
  } finally {
    if (number === requested) {
      document.body.dataset.state = "ready";
      document.body.dataset.loads = String(number);  // the number of the load now shown
    }
  }
}

async function submit(what, method, path, body, done) {
  try {
    const result = await api(method, path, body);
    say("ok", done(result));
  } catch (err) { refused(what, err); }
  await load();
}

$("who").addEventListener("submit", (ev) => {
  ev.preventDefault();
  sessionStorage.setItem(STORE, JSON.stringify({ user: $("user").value.trim(), token: $("token").value }));
  localStorage.setItem(STORE, $("user").value.trim());
  load();
});
$("refresh").addEventListener("click", load);
$("show-cancelled").addEventListener("change", load);

$("book-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const hours = Number($("length").value);
  const body = {
    study: $("study").value, models: $("models").value.split(/\s+/).filter(Boolean),
    start: isoFromLocal($("start").value), length_s: Number.isFinite(hours) ? hours * 3600 : $("length").value,
    picks: $("picks").value === "" ? null : Number($("picks").value),
    epochs: $("epochs").value === "" ? null : Number($("epochs").value), note: $("note").value,
  };
  submit("the booking", "POST", "/bookings", body, (b) => `booked: booking ${b.id}, ${shown(b.start)} to ${shown(b.end)}`);
});

$("window-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const body = { start: isoFromLocal($("win-start").value), end: isoFromLocal($("win-end").value), note: $("win-note").value };
  submit("opening the window", "POST", "/windows", body, (w) => `window ${w.id} opened`);
});

$("operator-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  submit("granting the operator role", "POST", "/operators", { name: $("grant-name").value }, (r) => `${r.granted} is an operator`);
});
$("clear-fault").addEventListener("click", () =>
  submit("clearing the fault", "POST", "/fault/clear", {}, (r) => `fault cleared: ${JSON.stringify(r.cleared)}`));

$("ics").addEventListener("click", async () => {
  // a download through fetch, since the feed, like every request, needs the user's headers
  const { user, token } = who();
  const headers = { "X-Cell-User": user };
  if (token) headers["Authorization"] = "Bearer " + token;
  const resp = await fetch("/calendar.ics?owner=" + encodeURIComponent(user), { headers });
  if (!resp.ok) {
    const p = await resp.json().catch(() => ({}));
    refused("the calendar feed", Object.assign(new Error(p.message), { status: resp.status, reason: p.error, field: p.field }));
    return;
  }
  const a = el("a", null, { href: URL.createObjectURL(await resp.blob()), download: `cell-${user}.ics` });
  a.click();
});

const saved = who();
$("user").value = saved.user || localStorage.getItem(STORE) || ""; $("token").value = saved.token;
load();
setInterval(() => { if (document.body.dataset.state === "ready" && who().user) load(); }, 15000);
