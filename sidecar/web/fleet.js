// ActProbe fleet page: one card per robot with its current and recent episodes' p over steps
// against tau, alerts marked, outcomes; a fleet summary on top. Live from /events (server-sent
// events: a whole state first, then only what changed). No external asset, no framework.
"use strict";

const RECENT = 4;          // episodes drawn per robot (the current one and the previous ones)
const W = 400, H = 150;    // chart viewBox
const PAD = { l: 26, r: 8, t: 8, b: 16 };

// Cards off the screen are redrawn at most every OFFSCREEN_REFRESH_MS, and at most
// OFFSCREEN_PER_FRAME of them in one frame (the rest in the next ones); a card coming into view
// is redrawn at once. Redrawn all at every update, 1,000 live robots took 358 ms of script a
// frame, 3 frames in 5 s (a review's run): the page froze.
const OFFSCREEN_REFRESH_MS = 5000, OFFSCREEN_PER_FRAME = 40;

const state = { traces: new Map(), doc: null, ratePrev: null, rate: null, dirty: false };
const cards = new Map();   // robot -> { el, sig, drawn (ms), visible }
const $ = (id) => document.getElementById(id);

function schedule() {
  if (!state.dirty) { state.dirty = true; requestAnimationFrame(render); }
}

const seen = new IntersectionObserver((entries) => {
  let due = false;
  for (const e of entries) {
    const c = cards.get(e.target.dataset.robot);
    if (!c) continue;
    c.visible = e.isIntersecting;
    if (c.visible && c.stale) due = true;
  }
  if (due) schedule();
}, { rootMargin: "300px" });

function esc(s) {
  return String(s ?? "").replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
}
const fmt = (v, d = 3) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(d));
const pct = (v) => (v === null || v === undefined ? "–" : (100 * v).toFixed(1) + " %");

function apply(doc) {
  for (const t of doc.traces) {
    const held = state.traces.get(t.uid);
    if (held && t.from > 0 && held.gen === t.gen) {
      held.steps.length = t.from; held.p.length = t.from;
      for (let i = 0; i < t.steps.length; i++) { held.steps.push(t.steps[i]); held.p.push(t.p[i]); }
      const { steps, p, from, ...rest } = t;
      Object.assign(held, rest);
    } else {
      state.traces.set(t.uid, { ...t });
    }
  }
  for (const uid of doc.removed || []) state.traces.delete(uid);
  const now = doc.time, chunks = doc.sidecar.chunks;
  if (state.ratePrev && now > state.ratePrev.time) {
    state.rate = Math.max(0, (chunks - state.ratePrev.chunks) / (now - state.ratePrev.time));
  }
  if (!state.ratePrev || now - state.ratePrev.time >= 2) state.ratePrev = { time: now, chunks };
  state.doc = doc;
  schedule();
}

function tile(k, v, s = "", bad = false) {
  return `<div class="tile${bad ? " bad" : ""}" data-k="${esc(k)}"><div class="k">${esc(k)}</div><div class="v">${v}</div><div class="s">${s}</div></div>`;
}

function renderSummary(doc, robots) {
  const f = doc.fleet, sc = doc.sidecar, lat = sc.latency_ms || {};
  const outcomes = Object.entries(f.by_outcome).map(([o, n]) => `${n} ${esc(o)}`).join(" · ");
  const successes = f.by_outcome.success || 0, failures = f.by_outcome.failure || 0;
  $("summary").innerHTML = [
    tile("robots", robots.length),
    tile("open episodes", sc.open_episodes),
    tile("episodes finished", f.episodes_finished, outcomes),
    tile("alert rate", pct(f.alert_rate), "of finished episodes"),
    tile("false alerts on successes", f.false_alerts_on_successes, `${pct(f.false_alert_rate)} of ${successes}`,
         f.false_alerts_on_successes > 0),
    tile("failures caught", f.failures_caught, `${pct(f.failure_detection_rate)} of ${failures}`),
    tile("chunks / s", state.rate === null ? "–" : state.rate.toFixed(0), `${sc.chunks} scored`),
    tile("processing ms", `${fmt(lat.p50)}`, `p99 ${fmt(lat.p99)}`),
    tile("alert threshold", fmt(sc.tau), `τ at alpha ${sc.alpha}`),
  ].join("");
  $("sidecar").textContent = `sidecar ${sc.id} · model ${sc.model?.name ?? "?"} v${sc.model?.version ?? "?"}`;
  const problems = [];
  if (!doc.ready) {
    for (const [name, c] of Object.entries(doc.checks)) if (!c.ok) problems.push(`not ready: ${name.replace(/_/g, " ")} failed`);
  }
  // while the log is not written (no file, or records held for the next one): its errors count
  // since start, and once a new file took the held records the banner has nothing to say
  if (sc.log && (!sc.log.file || sc.log.held_records > 0)) {
    problems.push(`log: ${sc.log.write_errors} write error(s), ${sc.log.held_records ?? 0} record(s) held, ` +
                  `${sc.log.dropped_records} dropped — ${sc.log.last_error ?? "no file open"}`);
  }
  const banner = $("banner");
  banner.hidden = problems.length === 0;
  banner.textContent = problems.join(" · ");
}

function chart(traces, tau) {
  let xmax = 10;
  for (const t of traces) if (t.step > xmax) xmax = t.step;
  const x = (s) => PAD.l + (s / xmax) * (W - PAD.l - PAD.r);
  const y = (p) => PAD.t + (1 - p) * (H - PAD.t - PAD.b);
  const parts = [`<rect class="frame" x="${PAD.l}" y="${PAD.t}" width="${W - PAD.l - PAD.r}" height="${H - PAD.t - PAD.b}"/>`];
  for (const g of [0, 0.5, 1]) {
    parts.push(`<line class="grid" x1="${PAD.l}" x2="${W - PAD.r}" y1="${y(g)}" y2="${y(g)}"/>`,
               `<text class="axis" x="${PAD.l - 3}" y="${y(g) + 3}" text-anchor="end">${g}</text>`);
  }
  parts.push(`<text class="axis" x="${PAD.l}" y="${H - 4}">0</text>`,
             `<text class="axis" x="${W - PAD.r}" y="${H - 4}" text-anchor="end">step ${xmax}</text>`);
  if (tau !== null && tau !== undefined) {
    parts.push(`<line class="tau" x1="${PAD.l}" x2="${W - PAD.r}" y1="${y(tau)}" y2="${y(tau)}"/>`,
               `<text class="tau-label" x="${W - PAD.r - 2}" y="${y(tau) - 3}" text-anchor="end">τ ${fmt(tau, 2)}</text>`);
  }
  traces.forEach((t, i) => {
    const current = i === traces.length - 1;
    const pts = [];
    for (let j = 0; j < t.steps.length; j++) pts.push(`${x(t.steps[j]).toFixed(1)},${y(t.p[j]).toFixed(1)}`);
    if (t.step > (t.steps[t.steps.length - 1] ?? -1) && t.p_last !== null) pts.push(`${x(t.step).toFixed(1)},${y(t.p_last).toFixed(1)}`);
    const cls = `curve${current ? " current" : ""}${t.alert_step !== null ? " alerted" : ""}`;
    parts.push(`<polyline class="${cls}" data-uid="${t.uid}" data-episode="${esc(t.episode)}" data-points="${pts.length}" ` +
               `data-last-step="${t.step}" points="${pts.join(" ")}"/>`);
  });
  traces.forEach((t, i) => {
    if (t.alert_step === null) return;
    const current = i === traces.length - 1, ax = x(t.alert_step), ay = y(t.alert_p);
    if (current) {
      parts.push(`<line class="alert-line" x1="${ax}" x2="${ax}" y1="${PAD.t}" y2="${H - PAD.b}"/>`,
                 `<text class="alert-label" x="${Math.min(ax + 3, W - PAD.r - 40)}" y="${PAD.t + 9}">ALERT @${t.alert_step}</text>`);
    }
    parts.push(`<circle class="alert-marker${current ? "" : " old"}" data-episode="${esc(t.episode)}" data-step="${t.alert_step}" ` +
               `cx="${ax}" cy="${ay}" r="${current ? 4 : 3}"/>`);
  });
  return `<svg class="chart" viewBox="0 0 ${W} ${H}" role="img" aria-label="p over steps">${parts.join("")}</svg>`;
}

function card(robot, traces, tau) {
  const cur = traces[traces.length - 1];
  const st = cur.outcome ? cur.outcome : (cur.alert_step !== null ? "alert" : "running");
  const label = cur.outcome ? `${cur.outcome}${cur.alert_step !== null ? " · alerted" : ""}` : (cur.alert_step !== null ? "ALERT" : "running");
  const cardState = cur.outcome ? "done" : st;
  const eps = traces.slice().reverse().map((t) => {
    const o = t.outcome || "open";
    const mark = { success: "✓", failure: "✗", unknown: "?", aborted: "⊘", open: "●" }[o] || "";
    return `<li class="${o}${t.alert_step !== null ? " alerted" : ""}" data-episode="${esc(t.episode)}" data-outcome="${o}" ` +
           `title="${esc(t.task || "")}">${mark} ${esc(t.episode)}${t.alert_step !== null ? " ⚠" : ""}</li>`;
  }).join("");
  const html = `<h2><span class="name">${esc(robot)}</span><span class="state ${st}">${esc(label)}</span></h2>` +
    `<div class="meta">episode <b>${esc(cur.episode)}</b> · step <b>${cur.step}</b> · p <b>${fmt(cur.p_last)}</b> · max <b>${fmt(cur.p_max)}</b>` +
    `${cur.task ? ` · ${esc(cur.task)}` : ""}</div>` + chart(traces, tau) + `<ol class="episodes">${eps}</ol>`;
  return { html, cardState };
}

function render() {
  state.dirty = false;
  const doc = state.doc;
  if (!doc) return;
  const byRobot = new Map();
  for (const t of state.traces.values()) {
    if (!byRobot.has(t.robot)) byRobot.set(t.robot, []);
    byRobot.get(t.robot).push(t);
  }
  const robots = [...byRobot.keys()].sort();
  renderSummary(doc, robots);
  const main = $("robots");
  if (robots.length && main.querySelector(".empty")) main.innerHTML = "";
  for (const [robot, c] of cards) {
    if (!byRobot.has(robot)) { seen.unobserve(c.el); c.el.remove(); cards.delete(robot); }
  }
  const now = performance.now();
  let prev = null, offscreen = 0, drawn = 0, left = false;
  for (const robot of robots) {
    const traces = byRobot.get(robot).sort((a, b) => a.uid - b.uid).slice(-RECENT);
    let c = cards.get(robot);
    if (!c) {
      const el = document.createElement("section");
      el.className = "robot";
      el.dataset.robot = robot;
      el.innerHTML = `<h2><span class="name">${esc(robot)}</span></h2>`;
      c = { el, sig: "", drawn: -Infinity, visible: false, stale: true };
      cards.set(robot, c);
      seen.observe(el);
    }
    const sig = traces.map((t) => `${t.uid}:${t.rev}`).join(",") + `|${doc.sidecar.tau}`;
    c.stale = sig !== c.sig;
    if (c.stale && !c.visible && now - c.drawn < OFFSCREEN_REFRESH_MS) left = true;  // redrawn later, or in view
    else if (c.stale && !c.visible && offscreen >= OFFSCREEN_PER_FRAME) left = true;  // in the next frames
    else if (c.stale) {
      if (!c.visible) offscreen++;
      drawn++;
      const { html, cardState } = card(robot, traces, doc.sidecar.tau);
      c.el.innerHTML = html;
      c.el.dataset.state = cardState;
      c.sig = sig;
      c.drawn = now;
      c.stale = false;
    }
    const want = prev ? prev.nextSibling : main.firstChild;
    if (want !== c.el) main.insertBefore(c.el, want);
    prev = c.el;
  }
  $("updated").textContent = "updated " + new Date(doc.time * 1000).toLocaleTimeString();
  // how many cards one frame redrew at most (the page's tests read it)
  document.body.dataset.mostDrawn = Math.max(+(document.body.dataset.mostDrawn || 0), drawn);
  if (offscreen >= OFFSCREEN_PER_FRAME) schedule();  // more off-screen cards are due: the next frame
  else if (left && !state.refresh) {  // off-screen cards not yet due: look again when they are
    state.refresh = setTimeout(() => { state.refresh = null; schedule(); }, OFFSCREEN_REFRESH_MS / 5);
  }
}

function connect() {
  const conn = $("conn");
  const es = new EventSource("events");
  es.addEventListener("update", (ev) => {
    conn.dataset.state = "live"; conn.textContent = "live";
    apply(JSON.parse(ev.data));
  });
  es.addEventListener("stalled", () => { conn.dataset.state = "stalled"; conn.textContent = "sidecar not answering"; });
  es.onerror = () => {
    conn.dataset.state = "reconnecting"; conn.textContent = "reconnecting";
    // A restarted sidecar starts from scratch: the next stream's first message is a whole state.
    state.traces.clear();
    // EventSource gives up on an answer that is not 200 and says nothing of it: a 401 (no token,
    // or the sidecar's token changed) would read "reconnecting" for good
    if (es.readyState === EventSource.CLOSED) {
      fetch("api/fleet").then((r) => {
        if (r.status === 401) { conn.dataset.state = "token"; conn.textContent = "needs the sidecar's token: open /?token=..."; }
        else setTimeout(connect, 2000);
      }, () => setTimeout(connect, 2000));
    }
  };
}

// opened with ?token=: the cookie the answer set carries it from now on, so take it out of the
// address bar (and of the history, and of a link copied from it)
if (new URLSearchParams(location.search).has("token")) history.replaceState(null, "", location.pathname);
connect();
