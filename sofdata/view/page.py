"""The viewer's single page: HTML with its CSS and JavaScript inline (works offline, no CDN).

It loads ``data/index.js`` for the episode list and ``data/ep/<id>.js`` for the
chosen episode (see ``render.py`` for every path), and shows the frame at the
slider's time, the selected flow version beside it (colour wheel and arrows),
the skill-token timeline (hover: codes and flow plan) and the actions.
"""

from __future__ import annotations

CSS = r"""
:root { --bg:#0f1115; --card:#181b21; --line:#2a2f38; --text:#e6e8eb; --dim:#98a0ab; --accent:#5aa9ff; }
* { box-sizing: border-box; }
[hidden] { display:none !important; }
body { margin:0; font:14px/1.4 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; background:var(--bg);
       color:var(--text); display:flex; height:100vh; overflow:hidden; }
aside { width:360px; min-width:300px; border-right:1px solid var(--line); display:flex; flex-direction:column; }
aside header { padding:14px 16px; border-bottom:1px solid var(--line); }
h1 { font-size:16px; margin:0 0 2px; } h2 { font-size:15px; margin:0; }
.dim { color:var(--dim); font-size:12px; }
#filter { width:100%; margin-top:8px; padding:6px 8px; background:var(--card); border:1px solid var(--line);
          color:var(--text); border-radius:6px; }
.list { overflow:auto; flex:1; }
table { border-collapse:collapse; width:100%; }
#episodes td { padding:7px 10px; border-bottom:1px solid var(--line); vertical-align:top; cursor:pointer; }
#episodes tr:hover td { background:#1e232b; }
#episodes tr.sel td { background:#1f3147; }
.id { font-weight:600; font-family:ui-monospace, monospace; font-size:12px; }
.badge { display:inline-block; padding:0 6px; margin:2px 3px 0 0; border-radius:9px; font-size:11px;
         background:#263040; color:#b9d6ff; }
.badge.sk { background:#32283f; color:#e0c4ff; } .badge.act { background:#233a2c; color:#b5f0c8; }
main { flex:1; overflow:auto; padding:16px 20px 40px; }
.meta { display:flex; gap:18px; flex-wrap:wrap; margin:4px 0 12px; }
.panels { display:grid; grid-template-columns:repeat(3, minmax(180px, 1fr)); gap:12px; }
.card { background:var(--card); border:1px solid var(--line); border-radius:10px; padding:10px; }
.card h3 { margin:0 0 8px; font-size:12px; font-weight:600; color:var(--dim); text-transform:uppercase;
           letter-spacing:.04em; min-height:26px; display:flex; justify-content:space-between; align-items:center; gap:8px; }
.view { width:100%; aspect-ratio: var(--ar, 4/3); background:#0b0c0f; border-radius:6px; object-fit:contain;
        image-rendering:pixelated; display:block; }
.empty { display:flex; align-items:center; justify-content:center; color:var(--dim); font-size:12px; }
select { background:#0f1115; color:var(--text); border:1px solid var(--line); border-radius:5px; padding:2px 4px; }
.controls { display:flex; align-items:center; gap:12px; margin:14px 0 6px; }
button { background:var(--accent); color:#061222; border:0; border-radius:6px; padding:6px 12px; font-weight:600;
         cursor:pointer; min-width:64px; }
input[type=range] { flex:1; accent-color:var(--accent); }
#frame-label { font-family:ui-monospace, monospace; font-size:12px; color:var(--dim); min-width:170px; text-align:right; }
.timeline { position:relative; height:34px; background:#0b0c0f; border-radius:6px; overflow:hidden; }
.band { position:absolute; top:0; bottom:0; border-right:1px solid rgba(0,0,0,.35); }
.cursor { position:absolute; top:-2px; bottom:-2px; width:2px; background:#fff; box-shadow:0 0 4px #000; pointer-events:none; }
#tooltip { position:fixed; pointer-events:none; background:#0b0c0f; border:1px solid var(--line); border-radius:8px;
           padding:8px; display:none; z-index:10; box-shadow:0 6px 20px rgba(0,0,0,.5); max-width:240px; }
#tooltip img { display:block; width:200px; border-radius:4px; margin-top:6px; image-rendering:pixelated; }
.row { margin-top:12px; }
svg text { fill:var(--dim); font-size:10px; font-family:ui-monospace, monospace; }
.wheel { width:22px; height:22px; vertical-align:middle; margin-right:6px; }
.tools { display:flex; align-items:center; white-space:nowrap; }
.caption { margin-top:6px; font-size:12px; color:var(--dim); font-family:ui-monospace, monospace; min-height:1.4em; }
"""

BODY = r"""
<aside>
  <header><h1 id="store-name">sofdata store</h1><div class="dim" id="store-summary"></div>
    <input id="filter" placeholder="filter by id, source or language"></header>
  <div class="list"><table><tbody id="episodes"></tbody></table></div>
</aside>
<main>
  <div id="empty" class="dim">Choose an episode on the left.</div>
  <section id="episode" hidden>
    <h2 id="ep-title"></h2>
    <div class="meta dim" id="ep-meta"></div>
    <div class="panels">
      <div class="card"><h3>Frame</h3><img id="frame-img" class="view" alt="frame">
        <div class="caption" id="frame-caption"></div></div>
      <div class="card"><h3><span>Flow</span>
        <span class="tools"><img class="wheel" src="img/wheel.png" alt="colour wheel" title="hue = direction, saturation = speed">
        <select id="flow-select" title="flow version"></select></span></h3>
        <img id="flow-color" class="view" alt="flow colour wheel"><div id="flow-none" class="view empty" hidden>no flow</div>
        <div class="caption" id="flow-label"></div></div>
      <div class="card"><h3>Flow arrows</h3><img id="flow-arrows" class="view" alt="flow arrows">
        <div id="arrows-none" class="view empty" hidden>no flow</div><div class="caption" id="arrows-label"></div></div>
    </div>
    <div class="controls"><button id="play">Play</button>
      <input id="frame-slider" type="range" min="0" max="0" value="0" step="1">
      <span id="frame-label"></span></div>
    <div class="card row"><h3><span>Skill tokens <span class="dim" id="skills-info"></span></span>
      <select id="skills-select"></select></h3><div id="timeline" class="timeline"></div></div>
    <div class="card row"><h3>Actions</h3><div id="actions"></div></div>
  </section>
</main>
<div id="tooltip"></div>
"""

JS = r"""
"use strict";
const loaded = {}, waiting = {};
window.SOF_DATA = (name, doc) => { loaded[name] = doc; (waiting[name] || []).forEach(f => f(doc)); delete waiting[name]; };
function load(name) {
  if (loaded[name]) return Promise.resolve(loaded[name]);
  return new Promise((resolve, reject) => {
    (waiting[name] = waiting[name] || []).push(resolve);
    const s = document.createElement("script");
    s.src = "data/" + name + ".js";
    s.onerror = () => reject(new Error("cannot load " + s.src));
    document.head.appendChild(s);
  });
}
const $ = id => document.getElementById(id);
const S = { index: null, ep: null, t: 0, flow: null, skills: null, timer: null };

function el(tag, attrs, ...kids) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) k === "class" ? e.className = v : e.setAttribute(k, v);
  kids.forEach(k => e.append(k));
  return e;
}
function codeColor(key) {
  let h = 2166136261;
  for (const c of key) h = Math.imul(h ^ c.charCodeAt(0), 16777619);
  return `hsl(${(h >>> 0) % 360}, 62%, ${46 + ((h >>> 9) % 16)}%)`;
}
function num(v) {
  const a = Math.abs(v);
  return a && (a >= 1e4 || a < 1e-2) ? v.toExponential(1) : String(+v.toPrecision(3));
}
function fmtFps(f) { return f ? (+f).toFixed(f % 1 ? 2 : 0) + " fps" : "? fps"; }

function renderList() {
  const q = $("filter").value.toLowerCase(), tb = $("episodes");
  tb.replaceChildren();
  for (const e of S.index.episodes) {
    if (q && !(e.id + " " + e.source + " " + e.language).toLowerCase().includes(q)) continue;
    const badges = el("div");
    e.flows.forEach(f => badges.append(el("span", { class: "badge" }, "flow " + f)));
    e.skills.forEach(s => badges.append(el("span", { class: "badge sk" }, "skills " + s)));
    if (e.has_actions) badges.append(el("span", { class: "badge act" }, "actions"));
    const tr = el("tr", { "data-id": e.id },
      el("td", {}, el("div", { class: "id" }, e.id),
        el("div", { class: "dim" }, `${e.source || "?"} · ${e.num_frames} frames · ${fmtFps(e.fps)}`),
        el("div", {}, e.language || el("span", { class: "dim" }, "(no language)")), badges));
    if (S.ep && S.ep.id === e.id) tr.classList.add("sel");
    tr.onclick = () => selectEpisode(e.id);
    tb.append(tr);
  }
}

function fillSelect(sel, names, keep) {
  sel.replaceChildren(...names.map(n => el("option", { value: n }, n)));
  if (!names.length) sel.append(el("option", { value: "" }, "none"));
  sel.value = names.includes(keep) ? keep : (names[0] || "");
  sel.disabled = names.length < 2;
}

async function selectEpisode(id, t) {
  stop();
  const ep = await load("ep/" + id);
  S.ep = ep;
  $("empty").hidden = true; $("episode").hidden = false;
  $("ep-title").textContent = ep.id;
  $("ep-meta").replaceChildren(...[
    "source " + (ep.source || "?"), ep.num_frames + " frames", fmtFps(ep.fps), ep.width + "x" + ep.height,
    ep.language ? "“" + ep.language + "”" : "no language", ep.actions ? ep.actions[0].length + "-d actions" : "no actions",
  ].map(s => el("span", {}, s)));
  document.documentElement.style.setProperty("--ar", ep.width + "/" + ep.height);
  fillSelect($("flow-select"), Object.keys(ep.flows), S.flow);
  fillSelect($("skills-select"), Object.keys(ep.skills), S.skills);
  S.flow = $("flow-select").value || null; S.skills = $("skills-select").value || null;
  const sl = $("frame-slider");
  sl.max = ep.num_frames - 1;
  renderTimeline(); renderActions(); renderList();
  setFrame(Math.min(t || 0, ep.num_frames - 1));
}

function setFrame(t) {
  const ep = S.ep; S.t = t;
  $("frame-slider").value = t;
  $("frame-img").src = `img/${ep.id}/frame/${t}.jpg`;
  for (let k = t + 1; k < Math.min(t + 4, ep.num_frames); k++) new Image().src = `img/${ep.id}/frame/${k}.jpg`;  // smooth play
  const ts = ep.timestamps[t];
  $("frame-label").textContent = `t = ${t} / ${ep.num_frames - 1} · ${ts.toFixed(2)} s`;
  $("frame-caption").textContent = `frame ${t} · ${ts.toFixed(2)} s`;
  renderFlow();
  if (S.moveActionCursor) S.moveActionCursor();
  document.querySelectorAll(".cursor").forEach(c => c.style.left = (100 * (t + 0.5) / ep.num_frames) + "%");
  history.replaceState(null, "", `#ep=${encodeURIComponent(ep.id)}&t=${t}`);
}

function renderFlow() {
  const ep = S.ep, f = S.flow && ep.flows[S.flow];
  const j = f ? f.field_of_frame[S.t] : -1;
  const show = j >= 0;
  $("flow-color").hidden = $("flow-arrows").hidden = !show;
  $("flow-none").hidden = $("arrows-none").hidden = show;
  $("flow-none").textContent = $("arrows-none").textContent = f ? "no flow field starts at this frame" : "no flow version";
  $("flow-label").textContent = f ? `${S.flow}` + (show ? ` · field ${j} · frames ${f.pairs[j][0]}→${f.pairs[j][1]}` : "") : "";
  $("arrows-label").textContent = f && show ? "arrows on frame " + f.pairs[j][0] + " (scaled to be seen)" : "";
  if (show) {
    $("flow-color").src = `img/${ep.id}/flow/${S.flow}/color/${j}.jpg`;
    $("flow-arrows").src = `img/${ep.id}/flow/${S.flow}/arrows/${j}.jpg`;
  }
}

function renderTimeline() {
  const ep = S.ep, box = $("timeline"), sk = S.skills && ep.skills[S.skills];
  box.replaceChildren();
  if (!sk) { box.append(el("div", { class: "view empty", style: "aspect-ratio:auto;height:100%" }, "no skill version"));
             $("skills-info").textContent = ""; return; }
  const n = ep.num_frames, segs = sk.segments;
  const codes = new Set(segs.map(s => s.key));
  $("skills-info").textContent = `· ${segs.length} segments · ${codes.size} distinct codes · plan: ${sk.decoder}`;
  segs.forEach((s, i) => {
    const next = i + 1 < segs.length ? segs[i + 1].start : s.end + 1;
    const end = Math.max(s.start + 1, Math.min(next, n));
    const b = el("div", { class: "band", "data-seg": i });
    b.style.left = (100 * s.start / n) + "%"; b.style.width = (100 * (end - s.start) / n) + "%";
    b.style.background = codeColor(s.key);
    b.onmousemove = ev => showTip(ev, s, i);
    b.onmouseleave = () => $("tooltip").style.display = "none";
    b.onclick = () => setFrame(s.start);
    box.append(b);
  });
  box.append(el("div", { class: "cursor" }));
}

function showTip(ev, s, i) {
  const tip = $("tooltip");
  if (tip.dataset.seg !== S.skills + i) {
    tip.dataset.seg = S.skills + i;
    tip.replaceChildren(el("div", {}, el("b", {}, "codes [" + s.codes.join(", ") + "]")),
      el("div", { class: "dim" }, `frames ${s.start}–${s.end}, segment ${i}`),
      el("img", { src: `img/${S.ep.id}/plan/${S.skills}/${i}.jpg`, alt: "flow plan" }));
  }
  tip.style.display = "block";
  tip.style.left = Math.min(ev.clientX + 14, innerWidth - 250) + "px";
  tip.style.top = Math.max(ev.clientY - 250, 8) + "px";
}

function renderActions() {
  const ep = S.ep, box = $("actions");
  box.replaceChildren();
  S.moveActionCursor = null;
  if (!ep.actions) { box.append(el("div", { class: "dim" }, "this episode has no actions")); return; }
  const T = ep.actions.length, D = ep.actions[0].length, W = 1000, rowH = 34, pad = 96;
  const ns = "http://www.w3.org/2000/svg";
  const svg = document.createElementNS(ns, "svg");
  svg.setAttribute("viewBox", `0 0 ${W} ${D * rowH + 4}`); svg.setAttribute("width", "100%");
  const mk = (tag, attrs) => { const e = document.createElementNS(ns, tag);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v); return e; };
  for (let d = 0; d < D; d++) {
    const col = ep.actions.map(r => r[d]);
    const lo = Math.min(...col), hi = Math.max(...col), span = hi - lo || 1, y0 = d * rowH + 2;
    const pts = col.map((v, t) => `${pad + (W - pad - 4) * (T > 1 ? t / (T - 1) : 0.5)},${y0 + rowH - 6 - (rowH - 10) * (v - lo) / span}`);
    svg.append(mk("line", { x1: pad, x2: W - 4, y1: y0 + rowH - 2, y2: y0 + rowH - 2, stroke: "#2a2f38" }));
    svg.append(mk("polyline", { points: pts.join(" "), fill: "none", stroke: `hsl(${(d * 47) % 360},70%,62%)`, "stroke-width": 1.6 }));
    const lab = mk("text", { x: 2, y: y0 + rowH / 2 + 3 }); lab.textContent = `a${d}`;
    const rng = mk("text", { x: 2, y: y0 + rowH / 2 + 14 }); rng.textContent = `${num(lo)} … ${num(hi)}`;
    rng.setAttribute("opacity", "0.7"); svg.append(rng);
    svg.append(lab);
  }
  const cur = mk("line", { id: "action-cursor", y1: 0, y2: D * rowH + 4, stroke: "#fff", "stroke-width": 1.5 });
  svg.append(cur);
  box.append(svg);
  const move = () => { const x = pad + (W - pad - 4) * (T > 1 ? Math.min(S.t, T - 1) / (T - 1) : 0.5);
                       cur.setAttribute("x1", x); cur.setAttribute("x2", x); };
  S.moveActionCursor = move; move();
}

function stop() { if (S.timer) clearInterval(S.timer); S.timer = null; $("play").textContent = "Play"; }
function play() {
  if (S.timer) return stop();
  $("play").textContent = "Pause";
  S.timer = setInterval(() => { setFrame((S.t + 1) % S.ep.num_frames); },
                        1000 / Math.min(S.ep.fps || 10, 30));
}

async function main() {
  S.index = await load("index");
  $("store-name").textContent = S.index.store;
  const n = S.index.episodes.length, frames = S.index.episodes.reduce((a, e) => a + e.num_frames, 0);
  $("store-summary").textContent = `${n} episode${n === 1 ? "" : "s"} · ${frames} frames · flow: ${S.index.products.flow.join(", ") || "none"} · skills: ${S.index.products.skills.join(", ") || "none"}`;
  $("filter").oninput = renderList;
  $("frame-slider").oninput = e => setFrame(+e.target.value);
  $("flow-select").onchange = e => { S.flow = e.target.value; renderFlow(); };
  $("skills-select").onchange = e => { S.skills = e.target.value; renderTimeline(); setFrame(S.t); };
  $("play").onclick = play;
  document.addEventListener("keydown", e => {
    if (!S.ep || e.target.tagName === "INPUT" && e.target.type !== "range") return;
    if (e.key === "ArrowRight") setFrame(Math.min(S.t + 1, S.ep.num_frames - 1));
    if (e.key === "ArrowLeft") setFrame(Math.max(S.t - 1, 0));
    if (e.key === " ") { e.preventDefault(); play(); }
  });
  renderList();
  const h = new URLSearchParams(location.hash.slice(1));
  const first = h.get("ep") || (S.index.episodes[0] && S.index.episodes[0].id);
  if (first) await selectEpisode(first, +(h.get("t") || 0));
  document.body.dataset.ready = "1";
}
main().catch(err => { document.body.dataset.error = err.message; $("empty").textContent = err.message; });
"""


def page_html(title: str = "sofdata viewer") -> str:
    return (f"<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\n"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n<title>{title}</title>\n"
            f"<style>{CSS}</style></head>\n<body>{BODY}<script>{JS}</script></body></html>\n")
