// The fe2dem job service's dashboard (issue 16): plain JavaScript on the REST API and
// its server-sent events; no build step. Served at / by services/api/dashboard.py.
"use strict";

(function () {
  const ROOT = document.querySelector('meta[name="fe2dem-root"]').content || "";
  const TOKEN_REQUIRED = document.querySelector('meta[name="fe2dem-token-required"]').content === "yes";
  const TOKEN_KEY = "fe2dem-token";
  const TERMINAL = new Set(["done", "failed", "cancelled"]);
  const LIST_PERIOD_MS = 1000;
  const WORKERS_PERIOD_MS = 1000;
  const $ = (id) => document.getElementById(id);

  const state = {
    token: sessionStorage.getItem(TOKEN_KEY) || "",
    jobs: [],
    selected: null, // job id shown in the panel
    stream: null, // AbortController of the selected job's event stream
    curveStep: -1, // the last step drawn
    curveFinal: false, // the curve of a finished job is drawn (no more to fetch)
    rows: [], // the load CSV's rows of the selected job
    chart: null,
    listTimer: null,
    workersTimer: null,
    workers: null, // the last GET /workers
  };

  // ------------------------------------------------------------------ HTTP
  function headers(extra) {
    const h = Object.assign({}, extra || {});
    if (state.token) h.Authorization = "Bearer " + state.token;
    return h;
  }

  async function api(method, path, body, contentType) {
    const init = { method: method, headers: headers(), cache: "no-store" };
    if (body !== undefined) {
      init.body = body;
      init.headers["Content-Type"] = contentType || "application/json";
    }
    let response, data;
    try {
      response = await fetch(ROOT + path, init);
      const type = response.headers.get("content-type") || "";
      data = type.startsWith("application/json") ? await response.json() : await response.text();
    } catch (err) {
      // the service is gone (stopped, restarting): status 0, never an unhandled rejection
      return { status: 0, data: { detail: "the service does not answer (" + err.message + ")" } };
    }
    if (response.status === 401) showLogin("The token was refused.");
    return { status: response.status, data: data, headers: response.headers };
  }

  function problem(answer) {
    const d = answer.data;
    if (d && typeof d === "object") {
      if (typeof d.message === "string") return d.message;
      if (typeof d.detail === "string") return d.detail;
    }
    return "HTTP " + answer.status;
  }

  // ------------------------------------------------------------------ login
  function showLogin(message) {
    stopAll();
    $("app").hidden = true;
    $("logout").hidden = true;
    $("login").hidden = false;
    $("login-message").textContent = message || "";
    $("token").focus();
  }

  function showApp() {
    $("login").hidden = true;
    $("app").hidden = false;
    $("logout").hidden = !state.token;
  }

  $("login-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    state.token = $("token").value.trim();
    const answer = await api("GET", "/jobs");
    if (answer.status === 200) {
      sessionStorage.setItem(TOKEN_KEY, state.token);
      $("token").value = "";
      start(answer.data.jobs);
    } else if (answer.status === 401) {
      state.token = "";
      showLogin("The token was refused.");
    } else {
      state.token = "";
      showLogin(problem(answer));
    }
  });

  $("logout").addEventListener("click", () => {
    sessionStorage.removeItem(TOKEN_KEY);
    state.token = "";
    showLogin("");
  });

  // ------------------------------------------------------------------ the job list
  function fmt(x, digits) {
    if (x === null || x === undefined || Number.isNaN(x)) return "–";
    return Number(x).toPrecision(digits || 4);
  }

  function fraction(job) {
    if (job.state === "done") return 1;
    return Math.max(0, Math.min(1, job.progress.load || 0));
  }

  function renderJobs() {
    const body = $("jobs").tBodies[0];
    body.replaceChildren();
    $("no-jobs").hidden = state.jobs.length > 0;
    for (const job of state.jobs) {
      const row = body.insertRow();
      row.dataset.id = job.id;
      row.dataset.state = job.state;
      if (job.id === state.selected) row.classList.add("selected");
      row.insertCell().textContent = job.name;
      const id = row.insertCell();
      id.innerHTML = "<code></code>";
      id.firstChild.textContent = job.id;
      const st = row.insertCell();
      st.className = "state state-" + job.state;
      st.textContent = job.state + (job.cancel_requested && !TERMINAL.has(job.state) ? " (cancelling)" : "");
      const bar = document.createElement("progress");
      bar.max = 1;
      bar.value = fraction(job);
      bar.title = "λ = " + fmt(job.progress.load, 3);
      row.insertCell().appendChild(bar);
      row.insertCell().textContent = job.submitted.replace("T", " ").replace(/\..*$/, "");
      const actions = row.insertCell();
      if (!TERMINAL.has(job.state) && !job.cancel_requested) {
        const b = document.createElement("button");
        b.type = "button";
        b.className = "cancel";
        b.textContent = "Cancel";
        b.addEventListener("click", (event) => {
          event.stopPropagation();
          cancel(job.id);
        });
        actions.appendChild(b);
      }
      row.addEventListener("click", () => select(job.id));
    }
  }

  async function refreshList() {
    let answer;
    try {
      answer = await api("GET", "/jobs");
    } catch (err) {
      $("jobs-message").textContent = "The service does not answer (" + err.message + ").";
      return;
    }
    if (answer.status !== 200) {
      if (answer.status !== 401) $("jobs-message").textContent = problem(answer);
      return;
    }
    $("jobs-message").textContent = "";
    state.jobs = answer.data.jobs;
    renderJobs();
    const shown = state.jobs.find((j) => j.id === state.selected);
    if (shown && !state.stream) showStatus(shown);
  }

  // ------------------------------------------------------------------ workers
  function workerState(w) {
    if (!w.alive) return "gone";
    if (w.quarantined_s > 0) return "quarantined";
    return "alive";
  }

  function renderWorkers() {
    const report = state.workers;
    const body = $("workers").tBodies[0];
    body.replaceChildren();
    $("no-workers").hidden = report.workers.length > 0;
    $("workers").hidden = report.workers.length === 0;
    $("workers-summary").textContent =
      report.alive + " alive, " + report.in_flight + " batches in flight, " + report.solved +
      " RVE solves, " + fmt(report.solves_per_s, 3) + " solves/s (last " + report.rate_window_s + " s)";
    for (const w of report.workers) {
      const row = body.insertRow();
      row.dataset.worker = w.worker;
      const st = workerState(w);
      row.dataset.state = st;
      row.insertCell().textContent = w.worker;
      const cell = row.insertCell();
      cell.className = "state worker-" + st;
      cell.textContent = st + (st === "quarantined" ? " (" + Math.ceil(w.quarantined_s) + " s)" : "");
      if (w.last_error) cell.title = w.last_error;
      const numbers = [w.in_flight, w.served, w.solved, fmt(w.solves_per_s, 3)];
      const names = ["in-flight", "served", "solved", "rate"];
      numbers.forEach((x, i) => {
        const c = row.insertCell();
        c.className = "num " + names[i];
        c.textContent = String(x);
      });
      const seen = row.insertCell();
      seen.textContent = w.last_seen ? new Date(w.last_seen * 1000).toLocaleTimeString() : "–";
    }
  }

  async function refreshWorkers() {
    let answer;
    try {
      answer = await api("GET", "/workers");
    } catch (err) {
      $("workers-message").textContent = "The service does not answer (" + err.message + ").";
      return;
    }
    if (answer.status !== 200) {
      if (answer.status !== 401) $("workers-message").textContent = problem(answer);
      return;
    }
    $("workers-message").textContent = "";
    state.workers = answer.data;
    renderWorkers();
  }

  function start(jobs) {
    showApp();
    state.jobs = jobs;
    renderJobs();
    clearInterval(state.listTimer);
    state.listTimer = setInterval(refreshList, LIST_PERIOD_MS);
    clearInterval(state.workersTimer);
    refreshWorkers();
    state.workersTimer = setInterval(refreshWorkers, WORKERS_PERIOD_MS);
    if (!state.selected) {
      const running = jobs.find((j) => j.state === "running");
      if (running) select(running.id);
    }
  }

  function stopAll() {
    clearInterval(state.listTimer);
    state.listTimer = null;
    clearInterval(state.workersTimer);
    state.workersTimer = null;
    if (state.stream) state.stream.abort();
    state.stream = null;
  }

  async function cancel(id) {
    const answer = await api("DELETE", "/jobs/" + encodeURIComponent(id));
    if (answer.status !== 200) $("jobs-message").textContent = problem(answer);
    refreshList();
  }

  // ------------------------------------------------------------------ submit
  $("toml-file").addEventListener("change", async () => {
    const file = $("toml-file").files[0];
    if (file) $("toml").value = await file.text();
  });

  // where a field is in the TOML text: "table.key" (and "table.0.key" for the first of an
  // array of tables) → its line (1-based), every prefix → the first line under it. A plain
  // scan of headers and keys, enough for a job file (not a TOML parser: the API is).
  function tomlLines(text) {
    const where = new Map();
    const seen = new Map();
    let table = [];
    const mark = (path, line) => {
      for (let k = 1; k <= path.length; k++) {
        const key = path.slice(0, k).join(".");
        if (!where.has(key)) where.set(key, line);
      }
    };
    const names = (s) => s.split(".").map((n) => n.trim().replace(/^["']|["']$/g, ""));
    text.split(/\r?\n/).forEach((raw, k) => {
      const line = raw.trim();
      let m;
      if ((m = line.match(/^\[\[\s*([^\]]+?)\s*\]\]/))) {
        const path = names(m[1]);
        const n = (seen.get(path.join(".")) ?? -1) + 1;
        seen.set(path.join("."), n);
        table = [...path, String(n)];
        mark(table, k + 1);
      } else if ((m = line.match(/^\[\s*([^\]]+?)\s*\]/))) {
        table = names(m[1]);
        mark(table, k + 1);
      } else if ((m = line.match(/^([A-Za-z0-9_\-."' ]+?)\s*=/))) {
        mark([...table, ...names(m[1])], k + 1);
      }
    });
    return where;
  }

  function lineOf(where, loc) {
    for (let k = loc.length; k > 0; k--) {
      const line = where.get(loc.slice(0, k).map(String).join("."));
      if (line) return line;
    }
    return null;
  }

  function showLine(line) {
    const area = $("toml");
    const lines = area.value.split("\n");
    const start = lines.slice(0, line - 1).reduce((n, l) => n + l.length + 1, 0);
    area.focus();
    area.setSelectionRange(start, start + lines[line - 1].length);
    const height = area.scrollHeight / Math.max(1, lines.length);
    area.scrollTop = Math.max(0, (line - 3) * height);
  }

  // one line per wrong field: its dotted name, then the wrong value and the admissible
  // ones as the 422's message gives them ("solver.method = 'x': Input should be ..."),
  // and the line of the TOML text it is on (a click selects it)
  function showFieldErrors(detail, message, text) {
    const places = tomlLines(text || "");
    const list = $("field-errors");
    list.replaceChildren();
    const lines = typeof message === "string" ? message.split("\n") : [];
    detail.forEach((item, k) => {
      const li = document.createElement("li");
      li.className = "field-error";
      const where = (item.loc || []).join(".") || "(top level)";
      li.dataset.field = where;
      const name = document.createElement("code");
      name.className = "field-name";
      name.textContent = where;
      const msg = document.createElement("span");
      msg.className = "field-msg";
      const line = lines.length === detail.length ? lines[k] : "";
      msg.textContent = line.startsWith(where) ? line.slice(where.length).replace(/^: /, "") : item.msg;
      li.append(name, msg);
      const fieldLine = (item.loc || []).length ? lineOf(places, item.loc) : null;
      if (fieldLine) {
        li.dataset.line = String(fieldLine);
        const at = document.createElement("button");
        at.type = "button";
        at.className = "field-line";
        at.textContent = "line " + fieldLine;
        at.addEventListener("click", () => showLine(fieldLine));
        li.append(" ", at);
      }
      list.appendChild(li);
    });
  }

  $("submit-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    $("field-errors").replaceChildren();
    $("submit-message").textContent = "submitting…";
    $("submit-message").className = "";
    let answer;
    const text = $("toml").value;
    try {
      answer = await api("POST", "/jobs/toml", text, "application/toml");
    } catch (err) {
      answer = { status: 0, data: err.message };
    }
    if (answer.status === 201) {
      $("submit-message").textContent = "queued as " + answer.data.id;
      await refreshList();
      select(answer.data.id);
    } else {
      $("submit-message").className = "problem";
      if (answer.status === 422 && Array.isArray(answer.data.detail)) {
        $("submit-message").textContent = "The job was refused:";
        showFieldErrors(answer.data.detail, answer.data.message, text);
      } else {
        $("submit-message").textContent = "The job was refused: " + problem(answer);
      }
    }
  });

  // ------------------------------------------------------------------ the job panel
  function select(id) {
    if (state.stream) state.stream.abort();
    state.stream = null;
    state.selected = id;
    state.curveStep = -1;
    state.curveFinal = false;
    state.rows = [];
    drawCurve();
    $("files").replaceChildren();
    $("files-section").hidden = true;
    $("job-panel").hidden = false;
    renderJobs();
    const job = state.jobs.find((j) => j.id === id);
    if (job) showStatus(job);
    follow(id);
  }

  function eta(job) {
    const rows = state.rows;
    if (job.state !== "running" || rows.length < 2) return "–";
    const spent = rows.slice(1).reduce((s, r) => s + (r.wall_s || 0), 0);
    const span = rows[rows.length - 1].load - rows[0].load;
    if (!(span > 0)) return "–";
    const left = (spent / span) * Math.max(0, 1 - (job.progress.load || 0));
    if (left < 60) return left.toFixed(0) + " s";
    if (left < 3600) return (left / 60).toFixed(1) + " min";
    return (left / 3600).toFixed(1) + " h";
  }

  function showStatus(job) {
    if (job.id !== state.selected) return;
    const p = job.progress;
    $("job-name").textContent = job.name;
    $("job-id").textContent = job.id;
    $("job-state").textContent = job.state + (job.cancel_requested && !TERMINAL.has(job.state) ? " (cancelling)" : "");
    $("job-state").className = "state state-" + job.state;
    $("live-load").textContent = fmt(p.load, 4);
    $("live-step").textContent = String(p.step);
    $("live-iteration").textContent = String(p.iteration);
    $("live-residual").textContent = p.residual === null ? "–" : Number(p.residual).toExponential(2);
    $("live-phase").textContent = p.phase + (p.points_total ? " (" + p.points_done + "/" + p.points_total + " points)" : "");
    $("live-eta").textContent = eta(job);
    $("live-progress").value = fraction(job);
    $("job-message").textContent = job.message && job.message !== job.state ? job.message : "";
    $("cancel").hidden = TERMINAL.has(job.state) || job.cancel_requested;
    // the load CSV exists once step 0 (λ = 0) is written: the iterations of step 1 have begun;
    // a finished job's is fetched if its result lists it (loadFiles)
    const started = p.phase === "solving" && (p.step >= 1 || p.iteration >= 1);
    if (job.state === "running" && started && p.step > state.curveStep) loadCurve(job);
    if (TERMINAL.has(job.state) && $("files-section").hidden) loadFiles(job);
  }

  $("cancel").addEventListener("click", () => {
    if (state.selected) cancel(state.selected);
  });

  // the server-sent events of a job, read with fetch (EventSource cannot send the token)
  async function follow(id) {
    const controller = new AbortController();
    state.stream = controller;
    let ended = false;
    try {
      const response = await fetch(ROOT + "/jobs/" + encodeURIComponent(id) + "/events", {
        headers: headers({ Accept: "text/event-stream" }),
        signal: controller.signal,
        cache: "no-store",
      });
      if (response.status === 401) {
        showLogin("The token was refused.");
        return;
      }
      if (!response.ok) return;
      const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
      let buffer = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += value.replace(/\r\n?/g, "\n");
        let cut;
        while ((cut = buffer.indexOf("\n\n")) >= 0) {
          const block = buffer.slice(0, cut);
          buffer = buffer.slice(cut + 2);
          const event = parseEvent(block);
          if (!event || event.kind === "shutdown") continue;
          onEvent(event.kind, event.data);
          if (event.kind === "state" && TERMINAL.has(event.data.state)) ended = true;
        }
      }
    } catch (err) {
      if (err.name === "AbortError") return;
    } finally {
      if (state.stream === controller) state.stream = null;
    }
    // the stream broke off before the job ended (the service restarted): follow again
    if (!ended && state.selected === id) setTimeout(() => state.selected === id && !state.stream && follow(id), 2000);
  }

  function parseEvent(block) {
    let kind = "message";
    const data = [];
    for (const line of block.split("\n")) {
      if (!line || line.startsWith(":")) continue;
      const at = line.indexOf(":");
      const key = at < 0 ? line : line.slice(0, at);
      let value = at < 0 ? "" : line.slice(at + 1);
      if (value.startsWith(" ")) value = value.slice(1);
      if (key === "event") kind = value;
      else if (key === "data") data.push(value);
    }
    if (!data.length) return null;
    try {
      return { kind: kind, data: JSON.parse(data.join("\n")) };
    } catch (err) {
      return null;
    }
  }

  function onEvent(kind, job) {
    const i = state.jobs.findIndex((j) => j.id === job.id);
    if (i >= 0) {
      state.jobs[i] = Object.assign({}, state.jobs[i], job);
      if (kind === "state") renderJobs();
      else {
        const row = $("jobs").querySelector('tr[data-id="' + CSS.escape(job.id) + '"] progress');
        if (row) row.value = fraction(job);
      }
    }
    showStatus(job);
  }

  // ------------------------------------------------------------------ the curve
  let curveLoading = false;
  let curveAgain = null; // a job whose curve was asked for while one was being fetched

  async function loadCurve(job) {
    if (curveLoading) {
      curveAgain = job;
      return;
    }
    curveLoading = true;
    try {
      const answer = await api("GET", "/jobs/" + encodeURIComponent(job.id) + "/files/load_displacement.csv");
      if (job.id !== state.selected) return;
      if (TERMINAL.has(job.state)) state.curveFinal = true;
      if (answer.status !== 200) return;
      state.rows = parseCsv(answer.data);
      state.curveStep = state.rows.length - 1;
      drawCurve();
      $("live-eta").textContent = eta(state.jobs.find((j) => j.id === job.id) || job);
    } finally {
      curveLoading = false;
      const again = curveAgain;
      curveAgain = null;
      if (again && again.id === state.selected && !state.curveFinal) loadCurve(again);
    }
  }

  function parseCsv(text) {
    const lines = text.trim().split(/\r?\n/);
    if (lines.length < 1) return [];
    const names = lines[0].split(",");
    return lines.slice(1).filter(Boolean).map((line) => {
      const cells = line.split(",");
      const row = {};
      names.forEach((n, k) => (row[n] = parseFloat(cells[k])));
      return row;
    });
  }

  // the loaded node set and direction: the displacement column moved the most (the
  // prescribed one), with its reaction
  function axes(rows) {
    if (!rows.length) return null;
    let best = null;
    for (const name of Object.keys(rows[0])) {
      if (!name.startsWith("u_")) continue;
      const reaction = "R_" + name.slice(2);
      if (!(reaction in rows[0])) continue;
      const reach = Math.max(...rows.map((r) => (Number.isFinite(r[name]) ? Math.abs(r[name]) : 0)));
      if (!best || reach > best.reach) best = { u: name, r: reaction, reach: reach };
    }
    return best && best.reach > 0 ? best : null;
  }

  // tick labels with three significant digits (uPlot's default rounds 1.5e-3 to -0.002)
  function ticks(u, splits) {
    return splits.map((v) => (Math.abs(v) < 1e-300 ? "0" : String(Number(v.toPrecision(3)))));
  }

  function drawCurve() {
    const box = $("curve");
    const rows = state.rows;
    const ax = axes(rows);
    let xs, ys, xLabel, yLabel;
    if (ax) {
      xs = rows.map((r) => r[ax.u]);
      ys = rows.map((r) => r[ax.r]);
      xLabel = ax.u.replace(/^u_/, "u ");
      yLabel = ax.r.replace(/^R_/, "R ");
    } else {
      xs = rows.map((r) => r.load);
      ys = rows.map((r) => r.step);
      xLabel = "λ";
      yLabel = "step";
    }
    // uPlot wants x ascending: order the points by displacement (a monotonic loading)
    const order = xs.map((_, k) => k).sort((a, b) => xs[a] - xs[b]);
    const data = [order.map((k) => xs[k]), order.map((k) => ys[k])];
    box.dataset.points = String(rows.length);
    $("curve-axes").textContent = rows.length ? yLabel + " against " + xLabel + " (" + rows.length + " accepted steps)" : "no accepted step yet";
    if (!window.uPlot) return;
    const width = Math.max(300, Math.min(box.clientWidth || 700, 1000));
    if (state.chart && state.chart.fe2demAxes === xLabel + "|" + yLabel) {
      state.chart.setData(data);
      return;
    }
    if (state.chart) state.chart.destroy();
    state.chart = new window.uPlot(
      {
        width: width,
        height: 300,
        scales: { x: { time: false } },
        axes: [
          { label: xLabel, values: ticks },
          { label: yLabel, values: ticks, size: 70 },
        ],
        series: [{ label: xLabel }, { label: yLabel, stroke: "#1f5fbf", width: 2, points: { show: true, size: 6 } }],
        legend: { show: true },
      },
      data,
      box
    );
    state.chart.fe2demAxes = xLabel + "|" + yLabel;
  }

  // ------------------------------------------------------------------ files
  async function loadFiles(job) {
    const id = job.id;
    $("files-section").hidden = false;
    const answer = await api("GET", "/jobs/" + encodeURIComponent(id) + "/result");
    const list = $("files");
    list.replaceChildren();
    if (answer.status !== 200) {
      const li = document.createElement("li");
      li.className = "note";
      li.textContent = problem(answer);
      list.appendChild(li);
      return;
    }
    if (!state.curveFinal && answer.data.files.some((f) => f.path === "load_displacement.csv")) loadCurve(job);
    for (const file of answer.data.files) {
      const li = document.createElement("li");
      const a = document.createElement("a");
      a.href = ROOT + file.url;
      a.className = "file";
      a.dataset.path = file.path;
      a.textContent = file.path;
      a.addEventListener("click", (event) => {
        if (!state.token) return; // a plain link does, no header needed
        event.preventDefault();
        download(a.href, file.path);
      });
      li.append(a, " (" + file.bytes.toLocaleString("en") + " bytes)");
      list.appendChild(li);
    }
  }

  // with a token a link cannot carry the header: fetch the file and save it from a blob
  async function download(url, path) {
    let response;
    try {
      response = await fetch(url, { headers: headers(), cache: "no-store" });
    } catch (err) {
      $("jobs-message").textContent = path + ": the service does not answer (" + err.message + ")";
      return;
    }
    if (!response.ok) {
      $("jobs-message").textContent = path + ": HTTP " + response.status;
      return;
    }
    const blob = URL.createObjectURL(await response.blob());
    const a = document.createElement("a");
    a.href = blob;
    a.download = path.split("/").pop();
    document.body.appendChild(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(blob), 10000);
  }

  // ------------------------------------------------------------------ start
  async function boot() {
    if (TOKEN_REQUIRED && !state.token) {
      showLogin("");
      return;
    }
    let answer;
    try {
      answer = await api("GET", "/jobs");
    } catch (err) {
      showLogin("The service does not answer (" + err.message + ").");
      return;
    }
    if (answer.status === 200) start(answer.data.jobs);
    else if (answer.status === 401) {
      const had = Boolean(state.token);
      state.token = "";
      sessionStorage.removeItem(TOKEN_KEY);
      showLogin(had ? "The token kept in this tab was refused." : "");
    } else showLogin(problem(answer));
  }

  window.fe2demDashboard = { state: state };
  boot();
})();
