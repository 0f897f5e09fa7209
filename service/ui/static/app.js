// The live view of tactile-serve: watches WS /v1/watch and polls /v1/models, /v1/sensors and /ui/calibrations.
// Plain JavaScript, no build step; uPlot (vendored, see service/ui/VENDORED.md) draws the time series.
// Everything the service sends is shown with textContent, never parsed as HTML (sensor ids and notes are user data).
"use strict";
(() => {
  const TARGETS = [["z", "mm"], ["Rx", "deg"], ["Ry", "deg"], ["Fx", "N"], ["Fy", "N"], ["Fz", "N"]];
  const COLOURS = ["#2457c5", "#c2410c", "#7c3aed", "#0f766e", "#b91c1c", "#1d4ed8"];
  const WINDOW_S = 15; // seconds of history per chart
  const DRAW_MS = 100; // charts redraw at most 10 times a second
  const POLL_MS = 2000; // the models page's refresh
  const STALE_S = 3; // a card with no answer for this long is greyed

  const state = {
    config: null,
    key: sessionStorage.getItem("tactile_ui_key") || "",
    cards: new Map(),
    tab: "live",
    ws: null,
    retry: null,
    messages: [], // arrival times of watch messages, for the rate shown in the header
    viewerDropped: 0,
  };

  // ---- small DOM helpers ------------------------------------------------------------------------------------
  function el(tag, attrs, ...children) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined) continue;
      if (k === "class") node.className = v;
      else node.setAttribute(k, v);
    }
    for (const c of children) node.append(c instanceof Node ? c : document.createTextNode(String(c)));
    return node;
  }
  const $ = (sel, root = document) => root.querySelector(sel);
  const fmt = (v, digits = 2) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(digits));

  function headers() {
    return state.key ? { "X-API-Key": state.key } : {};
  }

  function setConn(text, kind) {
    const c = $("#conn");
    c.textContent = text;
    c.className = "conn" + (kind ? " " + kind : "");
  }

  // ---- tabs ---------------------------------------------------------------------------------------------------
  function showTab(name) {
    state.tab = name;
    for (const b of document.querySelectorAll("nav button")) b.classList.toggle("active", b.dataset.tab === name);
    $("#tab-live").hidden = name !== "live";
    $("#tab-store").hidden = name !== "store";
    if (name === "store") pollStore();
    else for (const card of state.cards.values()) card.dirty = true;
  }

  // ---- the API key (TACTILE_UI_REQUIRE_KEY) -------------------------------------------------------------------
  function askForKey(message) {
    const form = $("#keyform");
    form.hidden = false;
    if (message) setConn(message, "bad");
    $("#key").focus();
  }

  $("#keyform").addEventListener("submit", (ev) => {
    ev.preventDefault();
    state.key = $("#key").value.trim();
    sessionStorage.setItem("tactile_ui_key", state.key);
    $("#keyform").hidden = true;
    connect();
    pollStore();
  });

  // ---- the watch socket ---------------------------------------------------------------------------------------
  function connect() {
    if (state.ws) {
      state.ws.onclose = null;
      state.ws.close();
    }
    clearTimeout(state.retry);
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const ws = new WebSocket(`${proto}//${location.host}/v1/watch`);
    state.ws = ws;
    let refused = null;
    ws.onopen = () => {
      if (state.config && state.config.require_key) ws.send(JSON.stringify({ api_key: state.key }));
    };
    ws.onmessage = (ev) => {
      const m = JSON.parse(ev.data);
      if (m.type === "hello") setConn("watching", "ok");
      else if (m.type === "predictions") onPredictions(m);
      else if (m.type === "error") refused = m;
    };
    ws.onclose = (ev) => {
      if (refused && (refused.code === "unauthorized" || refused.code === "forbidden")) {
        askForKey(refused.error);
        return; // waits for a key
      }
      setConn(refused ? refused.error : `disconnected (${ev.code}); reconnecting`, "bad");
      state.retry = setTimeout(connect, 1000);
    };
  }

  function onPredictions(m) {
    const now = performance.now();
    state.messages.push(now);
    state.viewerDropped = m.viewer_dropped;
    for (const item of m.items) {
      let card = state.cards.get(item.sensor);
      if (!card) card = makeCard(item.sensor);
      card.update(item, m.t);
    }
  }

  // ---- a sensor's card ----------------------------------------------------------------------------------------
  function makeCard(sensor) {
    $("#empty").hidden = true;
    const model = el("span", { class: "model" }, "");
    const age = el("span", { class: "age" }, "");
    const thumb = el("img", { class: "thumb", alt: `preprocessed frame of ${sensor}`, width: 96, height: 96 });
    const stats = el("dl", { class: "stats" });
    const statCells = {};
    for (const [key, label] of [
      ["latency", "latency p50 / p99"],
      ["rate", "answers/s"],
      ["dropped", "dropped (stream)"],
      ["answered", "answered"],
      ["ood", "distribution"],
      ["contact", "contact"],
      ["range", "out of range"],
    ]) {
      statCells[key] = el("dd", { "data-stat": key }, "–");
      stats.append(el("dt", {}, label), statCells[key]);
    }
    const charts = el("div", { class: "charts" });
    const node = el(
      "article",
      { class: "card", "data-sensor": sensor },
      el("div", { class: "card-head" }, el("h3", {}, sensor), model, age),
      el("div", { class: "card-body" }, thumb, stats),
      charts,
    );
    // Cards in id order.
    const after = [...state.cards.keys()].filter((s) => s > sensor).sort()[0];
    $("#cards").insertBefore(node, after ? state.cards.get(after).node : null);

    const t = [];
    const series = {};
    const plots = {};
    const vals = {};
    const boxes = {};
    TARGETS.forEach(([name, unit], i) => {
      series[name] = [];
      vals[name] = el("span", { class: "val", "data-target": name }, "–");
      const plotDiv = el("div", { class: "plot" });
      const unitSpan = el("span", { class: "unit" }, `${name} (${unit})`);
      boxes[name] = { node: el("div", { class: "chart", "data-chart": name }, el("div", { class: "chart-head" }, unitSpan, vals[name]), plotDiv), plotDiv, unitSpan, colour: COLOURS[i] };
      charts.append(boxes[name].node);
    });

    function plotFor(name) {
      if (plots[name]) return plots[name];
      const box = boxes[name];
      const width = Math.max(100, box.node.clientWidth || 130);
      plots[name] = new uPlot(
        {
          width,
          height: 70,
          legend: { show: false },
          cursor: { show: false },
          scales: { x: { time: true } },
          axes: [
            { show: false },
            {
              size: 38,
              space: 16,
              font: "10px system-ui",
              gap: 2,
              ticks: { show: false },
              grid: { stroke: "#eef0f4" },
            },
          ],
          series: [{}, { stroke: box.colour, width: 1.5, points: { show: false } }],
        },
        [t, series[name]],
        box.plotDiv,
      );
      return plots[name];
    }

    const card = {
      node,
      dirty: false,
      lastAt: 0,
      absent: new Set(),
      update(item, at) {
        card.lastAt = performance.now();
        model.textContent = `${item.model}:${item.version} · ${item.transport}`;
        const units = item.units || {};
        t.push(at);
        for (const [name] of TARGETS) {
          const v = item.values ? item.values[name] : undefined;
          if (v === undefined) {
            series[name].push(null);
            if (!card.absent.has(name)) {
              card.absent.add(name);
              const box = boxes[name];
              box.node.classList.add("absent");
              if (plots[name]) {
                plots[name].destroy();
                delete plots[name];
              }
              box.plotDiv.textContent = `absent: ${item.model}:${item.version} does not predict ${name}`;
            }
            vals[name].textContent = "absent";
          } else {
            series[name].push(v);
            if (card.absent.delete(name)) {
              boxes[name].node.classList.remove("absent");
              boxes[name].plotDiv.textContent = "";
            }
            if (units[name]) boxes[name].unitSpan.textContent = `${name} (${units[name]})`;
            vals[name].textContent = fmt(v, 2);
          }
        }
        while (t.length && t[0] < at - WINDOW_S) {
          t.shift();
          for (const [name] of TARGETS) series[name].shift();
        }
        statCells.latency.textContent = `${fmt(item.p50_ms, 1)} / ${fmt(item.p99_ms, 1)} ms`;
        statCells.rate.textContent = fmt(item.answers_per_s, 1);
        statCells.dropped.textContent = String(item.stream_dropped ?? "–");
        statCells.answered.textContent = String(item.answered ?? "–");
        const tr = item.trust || {};
        statCells.ood.replaceChildren(oodBadge(tr));
        statCells.contact.textContent =
          tr.contact === null || tr.contact === undefined ? "–" : `${tr.contact ? "yes" : "no"} (${tr.contact_basis || "?"})`;
        const oor = tr.out_of_range || [];
        statCells.range.replaceChildren(
          oor.length ? el("span", { class: "badge bad" }, oor.join(", ")) : el("span", { class: "badge ok" }, "none"),
        );
        if (item.thumbnail) thumb.src = item.thumbnail;
        card.dirty = true;
      },
      draw() {
        card.dirty = false;
        for (const [name] of TARGETS) {
          if (card.absent.has(name)) continue;
          plotFor(name).setData([t, series[name]]);
        }
      },
    };
    state.cards.set(sensor, card);
    return card;
  }

  function oodBadge(tr) {
    if (!tr.ood_level) return el("span", { class: "badge", title: tr.ood_reason || "" }, "no reference");
    const kind = { "in-distribution": "ok", shifted: "warn", far: "bad" }[tr.ood_level] || "";
    return el("span", { class: `badge ${kind}` }, `${tr.ood_level} (${fmt(tr.ood_score, 2)})`);
  }

  // Charts redraw on animation frames, at most every DRAW_MS, and only while the live tab shows.
  let lastDraw = 0;
  function frame(now) {
    if (state.tab === "live" && now - lastDraw >= DRAW_MS) {
      lastDraw = now;
      for (const card of state.cards.values()) if (card.dirty) card.draw();
    }
    requestAnimationFrame(frame);
  }

  setInterval(() => {
    const now = performance.now();
    state.messages = state.messages.filter((x) => now - x < 5000);
    const rate = state.messages.length / 5;
    $("#rate").textContent = `${rate.toFixed(1)} messages/s · ${state.viewerDropped} answers dropped to this viewer`;
    for (const card of state.cards.values()) {
      const s = (now - card.lastAt) / 1000;
      card.node.classList.toggle("stale", s > STALE_S);
      $(".age", card.node).textContent = `last answer ${s.toFixed(1)} s ago`;
    }
  }, 500);

  // ---- the models page ----------------------------------------------------------------------------------------
  async function getJSON(url, auth) {
    const r = await fetch(url, { headers: auth ? headers() : {} });
    const body = await r.json().catch(() => null);
    if (!r.ok) throw new Error((body && body.error) || `${url}: HTTP ${r.status}`);
    return { body, total: r.headers.get("X-Total-Count") };
  }

  function fill(table, rows) {
    const tbody = $("tbody", $(table));
    tbody.replaceChildren(...rows.map((cells) => el("tr", {}, ...cells.map((c) => (c instanceof Node ? el("td", {}, c) : el("td", {}, c ?? ""))))));
  }

  function note(id, text, bad) {
    const n = $(id);
    n.textContent = text;
    n.classList.toggle("err", !!bad);
  }

  async function pollModels() {
    try {
      const { body } = await getJSON("/v1/models", true);
      fill(
        "#models",
        body.map((m) => [
          m.name,
          m.versions.join(", "),
          Object.entries(m.aliases).map(([a, v]) => `${a}→${v}`).join(", "),
          m.default_version ?? "–",
          m.status + (m.last_error ? `: ${m.last_error.message}` : ""),
          m.loaded.map((l) => `${l.version} · ${l.refs.join(" ")} · ${l.sensors.length} sensors${l.adapters.length ? ` · ${l.adapters.length} adapters` : ""}`).join("\n"),
        ]),
      );
      note("#models-note", `${body.length} models`);
    } catch (e) {
      note("#models-note", e.message, true);
    }
  }

  async function pollSensors() {
    try {
      const { body, total } = await getJSON("/v1/sensors?limit=200", true);
      fill(
        "#sensors",
        body.map((s) => [s.id, s.model, s.version ?? "–", s.wanted_version ?? "–", s.status, s.error || s.notes || ""]),
      );
      note("#sensors-note", total && Number(total) > body.length ? `first ${body.length} of ${total}` : `${body.length} sensors`);
    } catch (e) {
      note("#sensors-note", e.message, true);
    }
  }

  async function pollCalibrations() {
    try {
      const { body, total } = await getJSON("/ui/calibrations?limit=50", true);
      fill(
        "#calibrations",
        body.map((j) => [
          j.id,
          j.sensor,
          j.status,
          el("span", {}, el("progress", { max: 1, value: j.progress ?? 0 }), ` ${Math.round((j.progress ?? 0) * 100)} %`),
          j.stage ?? "",
          j.eta_s === null || j.eta_s === undefined ? "" : `${Math.round(j.eta_s)} s`,
          String(j.frames),
          j.error ? el("span", { class: "err" }, j.error) : j.model ?? "",
        ]),
      );
      note("#calibrations-note", body.length ? `${body.length} of ${total} jobs` : "no calibration jobs");
    } catch (e) {
      note("#calibrations-note", e.message, true);
    }
  }

  function pollStore() {
    return Promise.all([pollModels(), pollSensors(), pollCalibrations()]);
  }

  setInterval(() => {
    if (state.tab === "store" && !document.hidden) pollStore();
  }, POLL_MS);

  // ---- start --------------------------------------------------------------------------------------------------
  for (const b of document.querySelectorAll("nav button")) b.addEventListener("click", () => showTab(b.dataset.tab));

  async function start() {
    try {
      state.config = (await getJSON("/ui/config", false)).body;
    } catch (e) {
      setConn(`cannot read /ui/config: ${e.message}`, "bad");
      setTimeout(start, 2000);
      return;
    }
    if (state.config.require_key && !state.key) {
      askForKey("this service needs its API key to watch (TACTILE_UI_REQUIRE_KEY)");
      return;
    }
    connect();
  }
  if (location.hash === "#store") showTab("store");
  requestAnimationFrame(frame);
  start();
})();
