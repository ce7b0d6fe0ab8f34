// The operator page: Plotly draws the field (importance image, trails, vehicles, 2 sigma circles) and J/J0;
// the live stream is server-sent events from /api/events, histories come from /api/history.
"use strict";

const COLOURS = ["#e53935", "#1e88e5", "#fdd835", "#8e24aa", "#00acc1", "#fb8c00", "#43a047", "#6d4c41"];
let state = null;
let history = { J: [], trails: {}, events: [] };
let psiVersion = -1;

function colour(id) { return COLOURS[(id - 1) % COLOURS.length]; }
function fmt(v, d) { return v === null || v === undefined ? "-" : Number(v).toFixed(d); }

function drawField() {
  if (!state) return;
  const vs = state.vehicles.filter(v => v.x !== null && v.y !== null);
  const traces = Object.entries(history.trails).map(([id, pts]) => ({
    type: "scatter", mode: "lines", x: pts.map(p => p[0]), y: pts.map(p => p[1]), hoverinfo: "skip",
    line: { color: colour(Number(id)), width: 1.5 }, name: `trail ${id}`, showlegend: false,
  }));
  traces.push({
    type: "scatter", mode: "markers+text", x: vs.map(v => v.x), y: vs.map(v => v.y),
    text: vs.map(v => v.name || String(v.id)), textposition: "top center", name: "vehicles", showlegend: false,
    marker: { size: 13, color: vs.map(v => colour(v.id)), line: { color: "#000", width: 1.5 },
              symbol: vs.map(v => (v.active ? "circle" : "x")) },
    hovertemplate: "vehicle %{text}<br>x %{x:.1f} m, y %{y:.1f} m<extra></extra>",
  });
  const shapes = [];
  if (state.sigma) {
    const r = 2 * state.sigma;
    for (const v of vs) {
      shapes.push({ type: "circle", xref: "x", yref: "y", x0: v.x - r, x1: v.x + r, y0: v.y - r, y1: v.y + r,
                    line: { color: colour(v.id), width: 1, dash: "dot" } });
    }
  }
  if (state.field) {
    const [x0, x1, y0, y1] = state.field;
    shapes.push({ type: "rect", xref: "x", yref: "y", x0, x1, y0, y1, line: { color: "#fff", width: 1 } });
  }
  const images = [];
  const ext = state.psi_extent;
  if (ext) {
    images.push({ source: `/api/psi.png?v=${psiVersion}`, xref: "x", yref: "y", x: ext[0], y: ext[3],
                  sizex: ext[1] - ext[0], sizey: ext[3] - ext[2], sizing: "stretch", layer: "below",
                  xanchor: "left", yanchor: "top" });
  }
  const range = ext || state.field;
  const layout = {
    margin: { l: 45, r: 10, t: 10, b: 40 }, images, shapes, plot_bgcolor: "#222", uirevision: "field",
    xaxis: { title: "x (m, across the rows)", range: range ? [range[0], range[1]] : undefined, zeroline: false },
    yaxis: { title: "y (m, along the rows)", range: range ? [range[2], range[3]] : undefined,
             scaleanchor: "x", zeroline: false },
  };
  Plotly.react("field", traces, layout, { displaylogo: false, responsive: true });
  document.getElementById("field").dataset.markers = String(vs.length);
}

function drawJ() {
  Plotly.react("jplot", [{ type: "scatter", mode: "lines", x: history.J.map(p => p[0]),
                           y: history.J.map(p => 100 * p[1]), line: { color: "#2e7d32" } }],
               { margin: { l: 45, r: 10, t: 25, b: 35 }, title: { text: "J / J0 (%)", font: { size: 13 } },
                 xaxis: { title: "t (s)" }, yaxis: { rangemode: "tozero" }, uirevision: "j" },
               { displaylogo: false, responsive: true });
}

function drawTable() {
  const body = document.querySelector("#vehicles tbody");
  body.replaceChildren(...state.vehicles.map(v => {
    const tr = document.createElement("tr");
    tr.dataset.vehicle = String(v.id);
    const cells = [v.name || v.id, v.phase, v.mode, v.armed ? "yes" : "no", fmt(v.alt, 1),
                   v.battery === null ? "-" : `${Math.round(100 * v.battery)} %`, `${fmt(v.link_age_s, 1)} s`];
    for (const c of cells) {
      const td = document.createElement("td");
      td.textContent = String(c);
      tr.appendChild(td);
    }
    if (v.link_age_s > 2) tr.lastChild.className = "stale";
    return tr;
  }));
}

function drawHeader() {
  document.getElementById("mission").textContent = state.mission || "";
  document.getElementById("t").textContent = fmt(state.t, 1);
  document.getElementById("jfrac").textContent =
    state.J_fraction === null ? "-" : `${(100 * state.J_fraction).toFixed(1)} %`;
  const up = state.vehicles.filter(v => v.armed && v.alt !== null && v.alt > 1).length;
  document.getElementById("airborne").textContent = `airborne ${up}/${state.vehicles.length}`;
  document.getElementById("finished").textContent = state.finished ? `ended: ${state.finished}` : "";
}

function drawEvents() {
  const ol = document.getElementById("events");
  ol.replaceChildren(...history.events.slice().reverse().map(e => {
    const li = document.createElement("li");
    const { wall, event, t, ...rest } = e;
    li.textContent = `${t === undefined || t === null ? "" : `[${Number(t).toFixed(1)} s] `}${event} ` +
                     Object.entries(rest).map(([k, v]) => `${k}=${v}`).join(" ");
    return li;
  }));
}

async function refreshHistory() {
  try {
    const r = await fetch("/api/history", { cache: "no-store" });
    history = await r.json();
    psiVersion = state ? state.version : psiVersion;
    drawJ();
    drawEvents();
    drawField();
  } catch (e) { /* the mission ended or the link dropped: keep the last picture */ }
}

function onState(s) {
  state = s;
  drawHeader();
  drawTable();
  drawField();
}

async function command(action) {
  const out = document.getElementById("cmd-result");
  const token = document.getElementById("token").value.trim();
  sessionStorage.setItem("fleet-bridge-token", token);
  const r = await fetch("/api/command", {
    method: "POST", headers: { "Content-Type": "application/json", "Authorization": `Bearer ${token}` },
    body: JSON.stringify({ action }),
  });
  const body = await r.json().catch(() => ({}));
  out.className = r.ok ? "accepted" : "refused";
  out.textContent = r.ok ? `${action}: ${body.result}` : `refused (${r.status}): ${body.error || ""}`;
  out.dataset.status = String(r.status);
}

document.querySelectorAll("#controls button").forEach(b => b.addEventListener("click", () => command(b.dataset.action)));
document.getElementById("token").value = sessionStorage.getItem("fleet-bridge-token") || "";
fetch("/api/state", { cache: "no-store" }).then(r => r.json()).then(onState).then(refreshHistory);
new EventSource("/api/events").onmessage = ev => onState(JSON.parse(ev.data));
setInterval(refreshHistory, 2000);
