/* standstill dashboard: plain JavaScript, no build step, no network but this service.
 *
 * Reads /api/v1 with the token the operator enters in the header's form (a read
 * token to look, a write token to start checks; none where the service allows
 * anonymous reads). The token is kept in sessionStorage: for this tab only, sent
 * in the Authorization header and never in a URL. Starts checks, follows a running
 * check over the text/event-stream at /api/v1/checks/{id}/live (read with fetch,
 * so the header goes along), and redraws a finished check's plots from its stored
 * trace. Styles are set through the CSSOM only (the page's CSP allows no inline
 * style or script). Plots: uPlot (vendored, MIT).
 */
"use strict";
(() => {
  const API = "/api/v1";
  const TOKEN_KEY = "standstill.token";
  const PAGE = 15;
  const $ = (sel) => document.querySelector(sel);

  const state = {
    checkId: null,      // the check shown in the check panel
    live: null,         // AbortController of the live stream
    charts: [],
    liveData: null,
    redraw: false,
    offset: 0,
    total: 0,
    aids: [],
    auth: "",           // "" | "needed" | "refused": what the last read said of the token
    commission: null,   // the actuator shown in the commissioning panel
  };

  // ------------------------------------------------------------------ http
  function token() { return sessionStorage.getItem(TOKEN_KEY) || ""; }

  function headers(extra) {
    const h = Object.assign({}, extra || {});
    const t = token();
    if (t) h.Authorization = "Bearer " + t;
    return h;
  }

  class ApiError extends Error {
    constructor(status, err) {
      super(err.message || ("HTTP " + status));
      this.status = status;
      this.code = err.code || ("http_" + status);
      this.details = err.details;
    }
  }

  async function failure(resp) {
    let err = { code: "http_" + resp.status, message: resp.statusText };
    try {
      const body = await resp.json();
      if (body && body.error) err = body.error;
    } catch (_) { /* not JSON */ }
    return new ApiError(resp.status, err);
  }

  const postJson = (b) => ({ method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify(b) });

  async function api(path, opts) {
    const o = opts || {};
    const resp = await fetch(path, Object.assign({}, o, { headers: headers(o.headers) }));
    if (!resp.ok) {
      const e = await failure(resp);
      if (!o.method || o.method === "GET") readRefused(e);
      throw e;
    }
    if (!o.method || o.method === "GET") readAllowed();
    return resp.json();
  }

  // A read refused for want of a (valid) token: ask for one, once, and say why.
  function readRefused(e) {
    const refused = e.status === 401 || (e.status === 403 && e.code === "reads_disabled");
    if (!refused) return;
    const was = state.auth;
    state.auth = token() ? "refused" : "needed";
    showTokenState();
    if (was !== state.auth) {
      say(e.code === "reads_disabled"
        ? "reads_disabled: " + e.message
        : (state.auth === "needed"
          ? "auth_required: this service needs an API token to read — enter it above."
          : e.code + ": the token was not accepted — enter a valid one above."), "error");
      $("#token").focus();
    }
  }

  function readAllowed() {
    if (!state.auth) return;
    state.auth = "";
    showTokenState();
    $("#message").hidden = true;
  }

  // --------------------------------------------------------------- display
  function say(text, kind) {
    const el = $("#message");
    el.textContent = text;
    el.className = "message " + (kind || "info");
    el.hidden = false;
  }

  function sayError(e) {
    let text = (e.code ? e.code + ": " : "") + e.message;
    if (e.status === 401 || e.status === 403) text += " — enter a valid API token above.";
    say(text, "error");
    if (e.status === 401 || e.status === 403) $("#token").focus();
  }

  function el(tag, attrs, children) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "text") node.textContent = v;
      else if (k === "style") Object.assign(node.style, v);  // CSSOM: allowed by the CSP
      else if (k.startsWith("data-")) node.setAttribute(k, v);
      else node[k] = v;
    }
    for (const c of children || []) node.append(c);
    return node;
  }

  const fmtMm = (m) => (m === null || m === undefined) ? "—" : (m * 1e3).toFixed(3) + " mm";
  const fmtSigned = (m) => (m === null || m === undefined)
    ? "—" : (m >= 0 ? "+" : "") + (m * 1e3).toFixed(3) + " mm";

  function estimate(r) {
    if (!r || r.y_hat_m === null || r.y_hat_m === undefined) return "—";
    const u = (r.uncertainty_m === null || r.uncertainty_m === undefined)
      ? "" : " ± " + (r.uncertainty_m * 1e3).toFixed(3);
    return (r.y_hat_m * 1e3).toFixed(3) + u + " mm";
  }

  function comparison(r) {
    if (!r) return "—";
    if (r.offset_m !== null && r.offset_m !== undefined) return "offset " + fmtSigned(r.offset_m);
    if (r.residual_m !== null && r.residual_m !== undefined) {
      return "residual " + fmtSigned(r.residual_m);
    }
    return "—";
  }

  // The leak check (issue 12): l/min (ANR) out of each chamber at the check's mean
  // pressure, beyond the valves' tabled leakage, with its 95 % half-width.
  function hasLeak(r) {
    return !!r && r.leak_p_l_min !== null && r.leak_p_l_min !== undefined;
  }

  function leakText(r) {
    if (!hasLeak(r)) return "—";
    const one = (side) => {
      const q = r[`leak_${side}_l_min`], u = r[`leak_${side}_u95_l_min`];
      if (q === null || q === undefined) return `${side.toUpperCase()} —`;
      return `${side.toUpperCase()} ${q.toFixed(2)}` + (u === null || u === undefined
        ? "" : ` ± ${u.toFixed(2)}`);
    };
    const bar = r.leak_pressure_p_pa ? ` at ${(r.leak_pressure_p_pa / 1e5).toFixed(1)} bar` : "";
    const base = r.leakage && r.leakage.baseline ? "" : " (no baseline: uncalibrated)";
    return `${one("p")} · ${one("n")} l/min${bar}` + (r.leaking
      ? ` — LEAK in ${r.leaking_chambers.toUpperCase()} (limit ${r.leak_limit_l_min} l/min)`
      : "") + base;
  }

  function calibText(r) {
    if (!r) return "—";
    const b = r.budget || {};
    const c = (b.calibration_m === null || b.calibration_m === undefined) ? ""
      : `, its share ± ${(b.calibration_m * 1e3).toFixed(3)} mm (1 σ)`;
    if (r.calibrated) return `calibrated v${r.calibration_version ?? "?"}${c}`;
    return "uncalibrated (the description's own uncertainty)";
  }

  function badge(health) {
    const n = health.ne107;
    const dark = n.letter === "S" || n.letter === "C";
    return el("span", {
      className: "badge",
      style: { background: n.colour, color: dark ? "#222" : "#fff" },
      title: health.reason || n.label,
      text: `${n.letter} · ${n.label}`,
      "data-health": health.status,
    });
  }

  function outcomeTag(outcome) {
    return el("span", { className: "outcome " + (outcome || "running"), text: outcome || "running" });
  }

  // ------------------------------------------------------------- actuators
  async function loadActuators() {
    let body;
    try {
      body = await api(API + "/actuators");
    } catch (e) {
      if (!state.auth) sayError(e);
      return;
    }
    const tbody = $("#actuators tbody");
    tbody.replaceChildren();
    if (body.items.length === 0) {
      tbody.append(el("tr", {}, [el("td", { colSpan: 6, className: "muted",
        text: "no actuator seen yet" })]));
    }
    for (const a of body.items) {
      const actions = el("td", { className: "actions" });
      const busy = !!a.active_check_id;
      if (a.sensor_kind === "incremental" || !a.sensor_kind) {
        actions.append(el("button", {
          type: "button", text: "Home", disabled: !a.present || busy,
          title: "homing: find the incremental encoder's offset",
          "data-action": "homing", "data-aid": a.aid,
        }));
      }
      if (a.sensor_kind === "absolute" || !a.sensor_kind) {
        actions.append(el("button", {
          type: "button", text: "Self-check", disabled: !a.present || busy,
          title: "compare the absolute position sensor with the estimate",
          "data-action": "self_check", "data-aid": a.aid,
        }));
      }
      actions.append(el("button", {
        type: "button", text: "Commission", title: "collect the points of its self-calibration",
        "data-action": "commission", "data-aid": a.aid,
      }));
      if (busy) {
        if (a.active_check_state === "queued") {
          actions.append(el("span", { className: "tag queued",
            text: `queued #${(a.queue_position ?? 0) + 1}`,
            title: "waiting for room in the real-time engine; it starts as soon as there is" }));
        }
        actions.append(el("button", { type: "button", text: "Watch",
          "data-action": "watch", "data-check": a.active_check_id }));
      }
      const last = a.last_result;
      const lastCell = el("td", {}, last ? [outcomeTag(last.outcome), " ",
        el("a", { href: "#", text: estimate(last), "data-action": "show",
          "data-check": last.check_id }),
        ...(last.leaking ? [" ", el("span", { className: "tag leak", text: "leak",
          title: leakText(last) })] : [])]
        : [el("span", { className: "muted", text: "—" })]);
      tbody.append(el("tr", { "data-aid": a.aid }, [
        el("td", {}, [el("a", { href: "#", text: a.aid, "data-action": "filter",
          "data-aid": a.aid })]),
        el("td", { text: a.present ? "yes" : "no", className: a.present ? "" : "muted" }),
        el("td", {}, [badge(a.health), el("div", { className: "reason",
          text: a.health.reason })]),
        el("td", { text: a.sensor_kind || "—" }),
        lastCell,
        actions,
      ]));
    }
    const aids = body.items.map((a) => a.aid);
    if (aids.join() !== state.aids.join()) {
      state.aids = aids;
      const sel = $("#f-aid");
      const cur = sel.value;
      sel.replaceChildren(el("option", { value: "", text: "all" }),
        ...aids.map((x) => el("option", { value: x, text: x })));
      sel.value = aids.includes(cur) ? cur : "";
    }
  }

  async function loadSchedule() {
    try {
      const body = await api(API + "/schedule");
      const tbody = $("#schedule tbody");
      tbody.replaceChildren(...body.items.map((p) => el("tr", {}, [
        el("td", { text: p.aid }), el("td", { text: p.kind }),
        el("td", { text: p.at ? p.at.replace("T", " ").replace("Z", "") : "—" }),
        el("td", { text: p.in_flight ? "running" : (p.attempt ? "retry " + p.attempt : "") }),
        el("td", { className: "muted", text: p.rule }),
      ])));
      if (body.items.length === 0) {
        tbody.append(el("tr", {}, [el("td", { className: "muted", text: "nothing planned" })]));
      }
    } catch (_) { /* the table stays as it was */ }
  }

  async function loadReady() {
    const node = $("#ready");
    try {
      const resp = await fetch("/readyz");
      const body = await resp.json();
      node.className = "ready " + (body.ready ? "yes" : "no");
      node.textContent = body.ready ? "ready" : "not ready";
      node.title = (body.reasons || []).join("; ") || "service ready";
    } catch (_) {
      node.className = "ready no";
      node.textContent = "unreachable";
    }
  }

  async function startCheck(aid, kind) {
    try {
      const body = await api(`${API}/actuators/${encodeURIComponent(aid)}/checks`,
        postJson({ kind }));
      say(`${kind === "homing" ? "Homing" : "Self-check"} of ${aid} queued as ${body.check_id}`);
      watch(body.check_id);
      loadActuators();
    } catch (e) {
      sayError(e);
    }
  }

  // ---------------------------------------------------------------- plots
  const PANELS = [
    { id: "plot-position", title: "position estimate (mm)" },
    { id: "plot-pressure", title: "pressures (bar abs)" },
    { id: "plot-force", title: "F − F0 (N)" },
    { id: "plot-criterion", title: "observability criterion" },
  ];
  const COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#444", "#9467bd"];

  function destroyCharts() {
    for (const c of state.charts) c.destroy();
    state.charts = [];
    for (const p of PANELS) $("#" + p.id).replaceChildren();
  }

  function makeCharts(seriesNames) {
    destroyCharts();
    const width = Math.max(320, $("#plots").clientWidth - 8);
    state.charts = PANELS.map((p, i) => {
      const names = seriesNames[i];
      const opts = {
        title: p.title,
        width,
        height: 170,
        scales: { x: { time: false } },
        cursor: { sync: { key: "standstill" } },
        legend: { live: true },
        axes: [{ label: "time (s)" }, {}],
        series: [{ label: "t (s)" }].concat(names.map((n, j) => ({
          label: n, stroke: COLOURS[j % COLOURS.length], width: 1.2, spanGaps: false,
        }))),
      };
      const data = [[]].concat(names.map(() => []));
      return new uPlot(opts, data, $("#" + p.id));
    });
  }

  function scaled(values, f, offset) {
    return values.map((v) => (v === null || v === undefined) ? null : (v - (offset || 0)) * f);
  }

  function drawTrace(trace, result) {
    const t = trace.t || [];
    const t0 = t.length ? t[0] : 0;
    const x = t.map((v) => v - t0);
    const f = trace.force_n || [];
    const f0 = f.find((v) => v !== null) || 0;
    const yFinal = result && result.y_hat_m !== null && result.y_hat_m !== undefined
      ? x.map(() => result.y_hat_m * 1e3) : null;
    const pos = [scaled(trace.y_hat || [], 1e3)];
    const posNames = ["ŷ"];
    if (yFinal) { pos.push(yFinal); posNames.push("final estimate"); }
    // Pressures: whichever of the columns the trace has (a trace kept from the
    // live stream has p_T only).
    const pNames = [];
    const pData = [];
    for (const [col, name] of [["p_p", "p_P"], ["p_n", "p_N"], ["p_t", "p_T"],
      ["p_t_d", "p_T^d"]]) {
      if (col === "p_t" && trace.p_p) continue;
      if (trace[col]) { pNames.push(name); pData.push(scaled(trace[col], 1e-5)); }
    }
    makeCharts([posNames, pNames, ["F − F0"], ["criterion"]]);
    const sets = [
      [x].concat(pos),
      [x].concat(pData),
      [x, scaled(f, 1, f0)],
      [x, trace.criterion_n || []],
    ];
    sets.forEach((d, i) => state.charts[i].setData(d));
  }

  function startLivePlots() {
    makeCharts([["ŷ"], ["p_T"], ["F − F0"], ["criterion"]]);
    state.liveData = { t: [], y: [], pt: [], f: [], c: [], t0: null, f0: null };
  }

  function pushLive(samples) {
    const d = state.liveData;
    if (!d) return;
    for (const s of samples) {
      if (d.t0 === null) d.t0 = s.t;
      if (d.f0 === null && s.force_n !== null) d.f0 = s.force_n;
      d.t.push(s.t - d.t0);
      d.y.push(s.y_hat === null ? null : s.y_hat * 1e3);
      d.pt.push(s.p_t === null ? null : s.p_t * 1e-5);
      d.f.push(s.force_n === null ? null : s.force_n - (d.f0 || 0));
      d.c.push(s.criterion);
    }
    if (!state.redraw) {
      state.redraw = true;
      requestAnimationFrame(() => {
        state.redraw = false;
        const dd = state.liveData;
        if (!dd || state.charts.length !== 4) return;
        state.charts[0].setData([dd.t, dd.y]);
        state.charts[1].setData([dd.t, dd.pt]);
        state.charts[2].setData([dd.t, dd.f]);
        state.charts[3].setData([dd.t, dd.c]);
      });
    }
  }

  // --------------------------------------------------------------- checks
  function showCheck(chk) {
    state.checkId = chk.check_id;
    const r = chk.result;
    $("#check-title").textContent = `${chk.check_id} · ${chk.kind} · ${chk.aid}`;
    $("#check-state").textContent = chk.state;
    $("#check-phase").textContent = chk.phase || "—";
    $("#check-outcome").replaceChildren(chk.outcome ? outcomeTag(chk.outcome) : "—");
    $("#check-outcome").dataset.outcome = chk.outcome || "";
    $("#check-reason").textContent = chk.reason || (r && r.reason) || "—";
    $("#check-estimate").textContent = estimate(r);
    $("#check-comparison").textContent = comparison(r);
    $("#check-calibration").textContent = calibText(r);
    $("#check-leak").textContent = leakText(r);
    $("#check-leak").classList.toggle("leaking", !!(r && r.leaking));
    $("#check-force").textContent = r && r.max_abs_force_n !== null && r.max_abs_force_n !== undefined
      ? r.max_abs_force_n.toFixed(1) + " N" : "—";
    $("#check-duration").textContent = r && r.duration_s !== null && r.duration_s !== undefined
      ? r.duration_s.toFixed(2) + " s" : "—";
    $("#link-csv").href = chk.links.trace_csv;
    $("#link-png").href = chk.links.report_png;
    $("#check-links").hidden = chk.state !== "finished";
  }

  async function showStored(checkId) {
    stopLive();
    let chk;
    try {
      chk = await api(`${API}/checks/${encodeURIComponent(checkId)}`);
    } catch (e) {
      sayError(e);
      return;
    }
    if (chk.state !== "finished") {
      watch(checkId);
      return;
    }
    showCheck(chk);
    try {
      const tr = await api(chk.links.trace);
      drawTrace(tr.trace, chk.result);
      $("#trace-source").textContent = tr.source === "store"
        ? `(${tr.points} stored points)` : `(${tr.points} points)`;
    } catch (e) {
      destroyCharts();
      $("#trace-source").textContent = e.code === "no_trace" ? "(no trace: nothing was measured)" : "";
      if (e.code !== "no_trace") sayError(e);
    }
  }

  function stopLive() {
    if (state.live) state.live.abort();
    state.live = null;
    state.liveData = null;
  }

  async function readEvents(resp, onEvent) {
    const reader = resp.body.getReader();
    const dec = new TextDecoder();
    let buf = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      buf += dec.decode(value, { stream: true }).replace(/\r\n/g, "\n");
      let cut;
      while ((cut = buf.indexOf("\n\n")) >= 0) {
        const block = buf.slice(0, cut);
        buf = buf.slice(cut + 2);
        let event = "message";
        const data = [];
        for (const line of block.split("\n")) {
          if (line.startsWith(":")) continue;
          if (line.startsWith("event:")) event = line.slice(6).trim();
          else if (line.startsWith("data:")) data.push(line.slice(5).replace(/^ /, ""));
        }
        if (data.length) onEvent(event, JSON.parse(data.join("\n")));
      }
    }
  }

  async function watch(checkId) {
    stopLive();
    const ctl = new AbortController();
    state.live = ctl;
    state.checkId = checkId;
    startLivePlots();
    $("#trace-source").textContent = "";
    let finished = false;
    try {
      const resp = await fetch(`${API}/checks/${encodeURIComponent(checkId)}/live`, {
        headers: headers({ Accept: "text/event-stream" }), signal: ctl.signal,
      });
      if (!resp.ok) throw await failure(resp);
      await readEvents(resp, (event, data) => {
        if (event === "status") showCheck(data);
        else if (event === "samples") {
          pushLive(data);
          const last = data[data.length - 1];
          if (last && last.phase) $("#check-phase").textContent = last.phase;
          $("#check-state").textContent = "running";
        } else if (event === "result") finished = true;
      });
    } catch (e) {
      if (ctl.signal.aborted) return;
      sayError(e);
    }
    if (state.live !== ctl) return;  // another check was selected meanwhile
    state.live = null;
    if (finished) {
      await showStored(checkId);
      loadActuators();
      loadHistory();
    } else {
      setTimeout(() => { if (state.checkId === checkId && !state.live) showStored(checkId); }, 2000);
    }
  }

  // -------------------------------------------------------------- history
  async function loadHistory() {
    const q = new URLSearchParams({ limit: String(PAGE), offset: String(state.offset) });
    for (const [id, key] of [["#f-aid", "aid"], ["#f-kind", "kind"], ["#f-outcome", "outcome"]]) {
      const v = $(id).value;
      if (v) q.set(key, v);
    }
    let page;
    try {
      page = await api(`${API}/checks?${q}`);
    } catch (e) {
      if (!state.auth) sayError(e);
      return;
    }
    state.total = page.total;
    const tbody = $("#history tbody");
    tbody.replaceChildren(...page.items.map((c) => {
      const r = c.result;
      return el("tr", { className: "clickable" + (c.check_id === state.checkId ? " selected" : ""),
        "data-action": "show", "data-check": c.check_id }, [
        el("td", { text: c.started_at.replace("T", " ").replace("Z", "") }),
        el("td", { text: c.aid }),
        el("td", { text: c.kind }),
        el("td", {}, [outcomeTag(c.outcome)]),
        el("td", { text: estimate(r) }),
        el("td", { text: comparison(r) }),
        el("td", { className: "reason", text: c.reason || "" }),
      ]);
    }));
    if (page.items.length === 0) {
      tbody.append(el("tr", {}, [el("td", { colSpan: 7, className: "muted",
        text: "no check yet" })]));
    }
    const first = page.total ? page.offset + 1 : 0;
    $("#page-info").textContent = `${first}–${page.offset + page.items.length} of ${page.total}`;
    $("#page-prev").disabled = page.offset === 0;
    $("#page-next").disabled = page.next_offset === null;
  }

  // ---------------------------------------------------------- commissioning
  const pct = (f) => `${f < 0 ? "−" : "+"}${Math.round(Math.abs(f) * 100)} %`;

  function commissionUrl(aid, tail) {
    return `${API}/actuators/${encodeURIComponent(aid)}/commissioning${tail || ""}`;
  }

  async function loadCommission() {
    const aid = state.commission;
    if (!aid) return;
    try {
      renderCommission(await api(commissionUrl(aid)));
    } catch (e) {
      if (e.status === 404) {
        // no such actuator, or a service without commissioning (no store): say it once
        state.commission = null;
        $("#commission-session").textContent = `${e.code}: ${e.message}`;
        $("#commission-steps tbody").replaceChildren();
        for (const b of document.querySelectorAll("#commission-actions button")) {
          b.hidden = b.getAttribute("data-action") !== "c-close";
        }
      } else if (!state.auth) {
        sayError(e);
      }
    }
  }

  function renderCommission(body) {
    if (body.aid !== state.commission) return;
    const p = body.plan || {};
    const h = body.half_stroke_m || 0;
    $("#commission-title").textContent = `— ${body.aid} (${p.sensor_kind || "?"} sensor)`;
    const pending = (body.pending_checks || []).length;
    const sess = $("#commission-session");
    sess.textContent = body.session
      ? `collecting points: ${p.points} taken${pending ? `, ${pending} check running` : ""}`
      : "no session (the service still fits from its ordinary checks)";
    sess.setAttribute("data-session", body.session ? "yes" : "no");
    const c = body.calibration;
    $("#commission-calibration").textContent = c
      ? `v${c.version}: valve ratio ${(c.ratio_error * 100).toFixed(2)} ± `
        + `${(c.sigma_ratio * 100).toFixed(2)} %, from ${c.points} checks`
        + (c.end_stops ? ` (${c.end_stops} at end stops)` : "")
        + (body.drift ? ` — drifted: ${body.drift}` : "")
      : "none yet: the results are uncalibrated";
    $("#commission-next").textContent = p.next || "—";
    $("#commission-note").textContent = body.note || "—";
    const tbody = $("#commission-steps tbody");
    tbody.replaceChildren(...(p.steps || []).map((st) => el("tr", {
      "data-step": st.name, "data-done": st.done ? "yes" : "no" }, [
      el("td", { text: st.name }),
      el("td", { text: `${pct(st.range[0])} … ${pct(st.range[1])}`
        + (st.end_stop ? " (anchored at its marked stop)" : ""), title: st.instruction }),
      el("td", { className: st.done ? "done" : "muted", text: st.done ? "✓ " + st.check_id : "—" }),
      el("td", { text: st.position_m === null || st.position_m === undefined
        ? "—" : fmtSigned(st.position_m) }),
    ])));
    // the stroke: −h … +h, the plan's bands, the marks and the points
    const bar = $("#commission-stroke");
    const x = (f) => `${(50 + 50 * Math.max(-1, Math.min(1, f))).toFixed(2)}%`;
    const parts = [el("div", { className: "centre", style: { left: "50%" } })];
    for (const st of p.steps || []) {
      parts.push(el("div", { className: "band" + (st.done ? " done" : ""), title: st.name,
        style: { left: x(st.range[0]), width: `${(50 * (st.range[1] - st.range[0])).toFixed(2)}%` } }));
    }
    if (h > 0) {
      for (const st of p.steps || []) {
        if (st.position_m !== null && st.position_m !== undefined) {
          parts.push(el("div", { className: "point", title: `${st.name}: ${fmtSigned(st.position_m)}`,
            style: { left: x(st.position_m / h) } }));
        }
      }
    }
    for (const side of p.marks || []) {
      parts.push(el("div", { className: "mark", title: `${side < 0 ? "−" : "+"} end stop marked`,
        style: { left: x(side) } }));
    }
    bar.replaceChildren(...parts);
    const inc = p.sensor_kind === "incremental";
    for (const b of document.querySelectorAll("#commission-actions button")) {
      const act = b.getAttribute("data-action");
      if (act === "c-mark") b.hidden = !inc || !body.session;
      if (act === "c-point" || act === "c-finish" || act === "c-cancel") b.hidden = !body.session;
      if (act === "c-start") b.hidden = !!body.session;
    }
  }

  function openCommission(aid) {
    state.commission = aid;
    $("#commission-section").hidden = false;
    $("#commission-title").textContent = `— ${aid}`;
    loadCommission();
  }

  async function commissionAction(action, at) {
    const aid = state.commission;
    if (!aid) return;
    const call = {
      "c-start": [commissionUrl(aid), { method: "POST" }],
      "c-mark": [commissionUrl(aid, "/stops"), postJson({ at })],
      "c-point": [commissionUrl(aid, "/points"), postJson({ at: "inside" })],
      "c-finish": [commissionUrl(aid, "/finish"), { method: "POST" }],
      "c-cancel": [commissionUrl(aid), { method: "DELETE" }],
    }[action];
    try {
      const body = await api(call[0], call[1]);
      renderCommission(body);
      if (body.note) say(`${aid}: ${body.note}`);
      if (action === "c-point" && body.check_id) {
        say(`${aid}: commissioning check ${body.check_id} started`);
        watch(body.check_id);
      }
    } catch (e) {
      sayError(e);
    }
  }

  // ------------------------------------------------------------- downloads
  async function download(ev) {
    // Plain links work while reads are open; with a token, fetch with it.
    if (!token()) return;
    ev.preventDefault();
    const a = ev.currentTarget;
    try {
      const resp = await fetch(a.href, { headers: headers() });
      if (!resp.ok) throw await failure(resp);
      const url = URL.createObjectURL(await resp.blob());
      const tmp = el("a", { href: url });
      if (a.hasAttribute("download")) tmp.download = a.href.split("/").pop();
      else tmp.target = "_blank";
      document.body.append(tmp);
      tmp.click();
      tmp.remove();
      setTimeout(() => URL.revokeObjectURL(url), 60000);
    } catch (e) {
      sayError(e);
    }
  }

  // ----------------------------------------------------------------- wiring
  function showTokenState() {
    const form = $("#token-form");
    form.classList.toggle("needs-token", !!state.auth);
    $("#token-state").textContent = state.auth === "needed" ? "token needed to read"
      : state.auth === "refused" ? "token refused" : (token() ? "token set" : "no token");
  }

  document.addEventListener("click", (ev) => {
    const target = ev.target.closest("[data-action]");
    if (!target) return;
    const action = target.getAttribute("data-action");
    if (action === "homing" || action === "self_check") {
      startCheck(target.getAttribute("data-aid"), action);
    } else if (action === "watch") {
      watch(target.getAttribute("data-check"));
    } else if (action === "show") {
      ev.preventDefault();
      showStored(target.getAttribute("data-check"));
    } else if (action === "commission") {
      openCommission(target.getAttribute("data-aid"));
    } else if (action === "c-close") {
      state.commission = null;
      $("#commission-section").hidden = true;
    } else if (action.startsWith("c-")) {
      commissionAction(action, target.getAttribute("data-at"));
    } else if (action === "filter") {
      ev.preventDefault();
      $("#f-aid").value = target.getAttribute("data-aid");
      state.offset = 0;
      loadHistory();
    }
  });

  $("#token-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const v = $("#token").value.trim();
    if (v) sessionStorage.setItem(TOKEN_KEY, v);
    $("#token").value = "";
    state.auth = "";
    showTokenState();
    say(v ? "Token saved for this tab." : "No token entered.");
    refresh();
  });
  $("#token-clear").addEventListener("click", () => {
    sessionStorage.removeItem(TOKEN_KEY);
    state.auth = "";
    showTokenState();
    say("Token forgotten.");
    refresh();
  });
  $("#history-filters").addEventListener("change", () => { state.offset = 0; loadHistory(); });
  $("#page-prev").addEventListener("click", () => {
    state.offset = Math.max(0, state.offset - PAGE);
    loadHistory();
  });
  $("#page-next").addEventListener("click", () => { state.offset += PAGE; loadHistory(); });
  $("#link-csv").addEventListener("click", download);
  $("#link-png").addEventListener("click", download);

  function refresh() {
    loadReady();
    loadActuators();
    loadSchedule();
    loadHistory();
  }

  showTokenState();
  refresh();
  setInterval(loadActuators, 2000);
  setInterval(loadCommission, 2000);
  setInterval(loadReady, 5000);
  setInterval(loadSchedule, 10000);
})();
