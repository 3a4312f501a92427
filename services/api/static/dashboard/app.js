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
    resetViews();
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
    $("solver-live").textContent = p.message ? "solver: " + p.message : "";
    maybeRefreshViews(job);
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
    // the steps accepted after rejected attempts: a third series, points only
    const marked = order.map((k) => (rejectedAt(rows[k].step) > 0 ? ys[k] : null));
    const data = [order.map((k) => xs[k]), order.map((k) => ys[k]), marked];
    box.dataset.points = String(rows.length);
    box.dataset.rejected = String(marked.filter((y) => y !== null).length);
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
        series: [
          { label: xLabel },
          { label: yLabel, stroke: "#1f5fbf", width: 2, points: { show: true, size: 6 } },
          {
            label: "after rejected attempts",
            stroke: "#b3261e",
            paths: () => null,
            points: { show: true, size: 12, width: 2, fill: "rgba(0,0,0,0)" },
          },
        ],
        legend: { show: true },
      },
      data,
      box
    );
    state.chart.fe2demAxes = xLabel + "|" + yLabel;
  }

  // ------------------------------------------------------------------ the views of a job
  // (issue 16): the field map on the mesh, the solver messages, one Gauss point's RVE and
  // stress path. Everything comes from GET /jobs/{id}/mesh, /fields, /fields/{step},
  // /messages, /gauss/{point} and /rve/{point}; it is refreshed when a step is accepted.
  // a running job without a mesh file yet, or whose index was not given: ask again at most
  // so often (not on every iteration's event)
  const VIEWS_RETRY_MS = 1000;
  // the step answers kept, bounded by their numbers (u, every field per point and per
  // element): a count of steps would let a large mesh's fill the heap. A 512-element job's
  // step is ~24 000 numbers (~0.46 MB of JSON), 20 M of them ~800 steps, ~8 bytes each as
  // V8's double arrays (~160 MB); bench/bench_dashboard.py reports the heap. A test lowers
  // it (window.fe2demDashboard.limits)
  const LIMITS = { cacheValues: 20e6 };
  // viridis at 10 stops (perceptually uniform, readable in grey and by colour-blind eyes)
  const VIRIDIS = [
    [68, 1, 84], [72, 40, 120], [62, 74, 137], [49, 104, 142], [38, 130, 142],
    [31, 158, 137], [53, 183, 121], [109, 205, 89], [180, 222, 44], [253, 231, 37],
  ];
  const CATEGORY_COLOURS = ["#2c7fb8", "#f0a202", "#d7301f", "#7a0177", "#41ab5d", "#636363"];
  const NO_VALUE = "#c8ccd4"; // a null (NaN) value
  const MAP_BACKGROUND = "#ffffff";
  const RVE_SIZE = 380; // CSS pixels of the RVE's square canvas

  function newViews() {
    return {
      mesh: null,
      steps: [], // GET /fields' steps
      fields: [], // GET /fields' fields
      cache: new Map(), // step → GET /fields/{step}, the least recently used first
      asking: new Map(), // step → its GET /fields/{step} in flight (shared by who wants it)
      cacheValues: 0, // the numbers the cache holds (LIMITS.cacheValues at most)
      want: -1, // the slider's step
      drawn: -1, // the step on the canvas
      follow: true, // the slider follows the newest step (until the user moves it)
      known: -1, // the newest step the index was loaded for
      final: false, // a finished job's views are loaded (nothing more to fetch)
      loading: false,
      again: false,
      triedAt: 0, // performance.now() of the last refreshViews
      indexFailed: false, // the last GET /fields was not answered (asked again after VIEWS_RETRY_MS)
      stepLoading: false,
      newestLoading: -1, // the newest step fetched for its range (colourRange)
      movedAt: 0, // performance.now() of the last slider move (the bench's draw time)
      selectedAt: performance.now(),
      first: true,
      frame: null, // the map's world → canvas transform
      xy: null, // the nodes as drawn (deformed × the scale)
      point: null, // the selected Gauss point
      path: null, // GET /gauss/{point}
      pathAsked: 0, // the requests of a path made (the newest one's answer is drawn)
      pathChart: null,
      rveKey: "",
      rveLoading: false,
      rveless: false, // a job without RVEs (neo-Hooke): no RVE is asked for
      drawQueued: false,
      meshListed: false, // the finished job's result lists fields/mesh.h5
    };
  }
  state.views = newViews();

  function jobUrl(id, tail) {
    return "/jobs/" + encodeURIComponent(id) + tail;
  }

  // called with every status of the selected job: the index, the messages and the path
  // are fetched again when a new step is accepted (not on every iteration's event)
  function maybeRefreshViews(job) {
    const v = state.views;
    if (v.final || job.state === "queued") return;
    const terminal = TERMINAL.has(job.state);
    // the mesh file is there before step 0's fields (when the load CSV is, showStatus):
    // asked for earlier it is a 404, an error in the console; a finished job's is
    // asked for when its result lists it (loadFiles)
    const p = job.progress;
    const iterated = p.step >= 1 || p.iteration >= 1;
    if (!terminal && !(p.phase === "solving" && iterated)) return;
    if (terminal && !v.mesh && !v.meshListed && !iterated) return;
    const newer = p.step > v.known || v.mesh === null;
    if (!terminal && !newer) return;
    // a failed index leaves the step unknown: without the wait every progress event (one
    // per solver iteration) would send /fields and /messages again, a flood while it fails
    const waiting = v.mesh === null || v.indexFailed;
    if (!terminal && waiting && performance.now() - v.triedAt < VIEWS_RETRY_MS) return;
    refreshViews(job);
  }

  async function refreshViews(job) {
    const v = state.views;
    if (v.loading) {
      v.again = true;
      return;
    }
    v.loading = true;
    v.triedAt = performance.now();
    try {
      const step = job.progress.step;
      // all three at once (a round trip less before the first draw); the index is shown
      // once the mesh is there
      const mesh = v.mesh ? null : loadMesh(job.id, v);
      const index = api("GET", jobUrl(job.id, "/fields"));
      await Promise.all([mesh, loadMessages(job.id)]);
      if (v !== state.views || !v.mesh) return;
      // an index not given (status 0 while the service restarts, a 409) is asked for
      // again on the next status: the step is not known yet, the views not final
      const shown = showIndex(await index, v);
      if (v !== state.views) return;
      v.indexFailed = !shown;
      if (!shown) return;
      v.known = Math.max(v.known, step);
      if (TERMINAL.has(job.state)) v.final = true;
      if (v.point !== null) loadPath(job.id, v);
      if (v.point !== null && !v.rveless) loadRve(); // one not given before is asked again
    } finally {
      v.loading = false;
      if (v.again && v === state.views) {
        v.again = false;
        const now = state.jobs.find((j) => j.id === state.selected);
        if (now) maybeRefreshViews(now);
      }
    }
  }

  // ---- the mesh and the index of steps and fields
  async function loadMesh(id, v) {
    const answer = await api("GET", jobUrl(id, "/mesh"));
    if (v !== state.views) return;
    if (answer.status !== 200) {
      $("map-message").textContent = problem(answer);
      return;
    }
    v.mesh = prepareMesh(answer.data);
  }

  // per element its corners and, when it has one Gauss point per corner, which corner
  // each point is next to: the map then colours the quarter of the element at that
  // corner by that point (a 2 × 1 mesh still shows 8 values)
  function prepareMesh(mesh) {
    const per = mesh.gauss_per_element;
    mesh.quarters = mesh.outline.map((corners, e) => {
      if (corners.length !== per) return null;
      const taken = new Set();
      const order = [];
      for (let j = 0; j < per; j++) {
        const [gx, gy] = mesh.gauss[e * per + j];
        let best = -1;
        let dist = Infinity;
        corners.forEach((n, i) => {
          const d = (mesh.nodes[n][0] - gx) ** 2 + (mesh.nodes[n][1] - gy) ** 2;
          if (d < dist) [best, dist] = [i, d];
        });
        taken.add(best);
        order.push(best);
      }
      return taken.size === per ? order : null;
    });
    return mesh;
  }

  // true once the index is shown (the caller then knows its step)
  function showIndex(answer, v) {
    if (v !== state.views) return false;
    if (answer.status !== 200) {
      $("map-message").textContent = problem(answer);
      return false;
    }
    $("map-message").textContent = MAP_HINT;
    v.steps = answer.data.steps;
    v.fields = answer.data.fields;
    fillFieldSelect(v.fields);
    drawCurve(); // its markers of rejected attempts
    const slider = $("step-slider");
    const last = v.steps.length - 1;
    $("map-section").hidden = last < 0;
    if (last < 0) return true;
    slider.max = String(last);
    if (v.follow || v.want < 0) {
      slider.value = String(last);
      showStep(last);
    } else stepLabel();
    return true;
  }

  function fillFieldSelect(fields) {
    const select = $("field-select");
    const keep = select.value || "dev_strain";
    const names = fields.map((f) => f.name);
    if ([...select.options].map((o) => o.value).join() === names.join()) return;
    select.replaceChildren();
    for (const f of fields) {
      const option = document.createElement("option");
      option.value = f.name;
      option.textContent = f.label || f.name;
      select.appendChild(option);
    }
    select.value = names.includes(keep) ? keep : names[0] || "";
  }

  function fieldInfo(name) {
    return state.views.fields.find((f) => f.name === name) || { name: name, kind: "real" };
  }

  function stepLabel() {
    const v = state.views;
    const s = v.steps[v.want];
    $("step-label").textContent = s
      ? "step " + s.step + " of " + (v.steps.length - 1) + ", λ = " + fmt(s.load, 4) +
        (s.rejected ? " (" + s.rejected + " rejected)" : "")
      : "";
  }

  // ---- one step's fields: cached; while one is fetched only the newest wish waits, so a
  // dragged slider does not queue a request per position
  function showStep(k) {
    const v = state.views;
    v.want = k;
    stepLabel();
    if (v.cache.has(k)) {
      touch(v, k);
      drawSoon();
      if (v.point !== null && !v.rveless) loadRve();
      return;
    }
    if (!v.stepLoading) fetchStep(k);
  }

  // a cache hit moves its step to the end of the eviction order (least recently used first)
  function touch(v, k) {
    const data = v.cache.get(k);
    v.cache.delete(k);
    v.cache.set(k, data);
  }

  // GET /fields/{k}, one request per step at a time: the slider's fetch and the newest
  // step's (its range) share it when they want the same step
  function askStep(v, k) {
    if (!v.asking.has(k)) {
      const asked = api("GET", jobUrl(state.selected, "/fields/" + k));
      v.asking.set(k, asked);
      asked.then(() => v.asking.delete(k));
    }
    return v.asking.get(k);
  }

  // at most one draw per frame: a slider dragged over fetched steps sends many input
  // events a frame, each would otherwise draw the whole mesh
  function drawSoon() {
    const v = state.views;
    if (v.drawQueued) return;
    v.drawQueued = true;
    requestAnimationFrame(() => {
      v.drawQueued = false;
      if (v === state.views) drawMap();
    });
  }

  async function fetchStep(k) {
    const v = state.views;
    v.stepLoading = true;
    try {
      const answer = await askStep(v, k);
      if (v !== state.views) return;
      if (answer.status === 200) keep(v, k, answer.data);
      else $("map-message").textContent = problem(answer);
    } finally {
      v.stepLoading = false;
    }
    if (v !== state.views) return;
    if (v.cache.has(v.want)) {
      drawMap();
      if (v.point !== null && !v.rveless) loadRve();
    } else if (v.want !== k) fetchStep(v.want);
  }

  // how many numbers a step answer holds (its heap is about proportional)
  function countValues(data) {
    let n = 2 * data.u.length;
    for (const block of [data.gauss, data.element]) for (const xs of Object.values(block || {})) n += xs.length;
    return n;
  }

  // a step answer into the cache; the least recently used out while over the bound, never
  // the newest step (its range colours the others), the slider's (to be drawn) nor the one
  // on the canvas: drawMap, pick and the controls need it, and nothing would fetch it again
  function keep(v, k, data) {
    if (v.cache.has(k)) {
      v.cacheValues -= v.cache.get(k).fe2demValues;
      v.cache.delete(k); // set again at the end of the order
    }
    data.fe2demValues = countValues(data);
    v.cache.set(k, data);
    v.cacheValues += data.fe2demValues;
    trim(v);
  }

  // the bound kept but for the three steps needed; the canvas's old step is let go once
  // the new one is drawn (noteDrawn), so the cache is over it for one draw at most
  function trim(v) {
    const kept = new Set([v.steps.length - 1, v.want, v.drawn]);
    for (const old of [...v.cache.keys()]) {
      if (v.cacheValues <= LIMITS.cacheValues) break;
      if (kept.has(old)) continue;
      v.cacheValues -= v.cache.get(old).fe2demValues;
      v.cache.delete(old);
    }
  }

  $("step-slider").addEventListener("input", () => {
    const v = state.views;
    const slider = $("step-slider");
    v.follow = Number(slider.value) === Number(slider.max); // at the end: follow again
    v.movedAt = performance.now();
    showStep(Number(slider.value));
  });
  for (const id of ["field-select", "field-where", "field-range", "disp-scale"]) {
    $(id).addEventListener("input", () => drawMap());
  }

  // ---- the map
  function colourOf(t) {
    if (!Number.isFinite(t)) return NO_VALUE;
    const x = Math.max(0, Math.min(1, t)) * (VIRIDIS.length - 1);
    const i = Math.min(VIRIDIS.length - 2, Math.floor(x));
    const f = x - i;
    const c = VIRIDIS[i].map((a, j) => Math.round(a + f * (VIRIDIS[i + 1][j] - a)));
    return "rgb(" + c.join(",") + ")";
  }

  function categoryColour(value) {
    if (value === null || value === undefined) return NO_VALUE;
    return CATEGORY_COLOURS[Math.abs(Math.round(value)) % CATEGORY_COLOURS.length];
  }

  function range(values) {
    let lo = Infinity;
    let hi = -Infinity;
    for (const x of values) {
      if (x === null || !Number.isFinite(x)) continue;
      if (x < lo) lo = x;
      if (x > hi) hi = x;
    }
    return lo <= hi ? [lo, hi] : [0, 0];
  }

  function deformed(mesh, u, scale) {
    return mesh.nodes.map(([x, y], n) => [x + scale * u[n][0], y + scale * u[n][1]]);
  }

  // a canvas of width × height CSS pixels backed by as many device pixels (sharp on a
  // high-density screen); everything is drawn in CSS pixels through the context's transform
  function fitCanvas(canvas, width, height) {
    const dpr = window.devicePixelRatio || 1;
    const [w, h] = [Math.round(width * dpr), Math.round(height * dpr)];
    if (canvas.width !== w) canvas.width = w;
    if (canvas.height !== h) canvas.height = h;
    canvas.style.width = width + "px";
    canvas.style.height = height + "px";
    canvas.fe2demSize = [width, height];
    return dpr;
  }

  function cssSize(canvas) {
    return canvas.fe2demSize || [canvas.width, canvas.height];
  }

  // world → canvas: the deformed and the reference mesh fit, y up, equal scales
  // [x0, x1, y0, y1] of points [[x, y], ...] (each widened by radius(i) when given)
  function boundsOf(points, radius) {
    let [x0, x1, y0, y1] = [Infinity, -Infinity, Infinity, -Infinity];
    points.forEach(([x, y], i) => {
      const r = radius ? radius(i) : 0;
      x0 = Math.min(x0, x - r);
      x1 = Math.max(x1, x + r);
      y0 = Math.min(y0, y - r);
      y1 = Math.max(y1, y + r);
    });
    return [x0, x1, y0, y1];
  }

  // the scale and origin that fit the box [x0, x1, y0, y1] into the canvas, centred, with a
  // margin of pad pixels (y up): pixel = (ox + s x, oy − s y)
  function fitBox(canvas, [x0, x1, y0, y1], pad) {
    const [W, H] = cssSize(canvas);
    const s = Math.min((W - 2 * pad) / (x1 - x0 || 1), (H - 2 * pad) / (y1 - y0 || 1));
    return { s: s, ox: W / 2 - (s * (x0 + x1)) / 2, oy: H / 2 + (s * (y0 + y1)) / 2 };
  }

  function mapFrame(canvas, mesh, xy) {
    return fitBox(canvas, boundsOf(mesh.nodes.concat(xy)), 16);
  }

  function sizeMap(canvas, mesh) {
    const [x0, x1, y0, y1] = boundsOf(mesh.nodes);
    const width = Math.max(320, Math.min(800, (canvas.parentElement.clientWidth || 900) - 180));
    const aspect = (y1 - y0) / (x1 - x0 || 1);
    const height = Math.round(Math.max(200, Math.min(520, width * aspect + 40)));
    return fitCanvas(canvas, width, height);
  }

  function polygon(ctx, frame, points) {
    ctx.beginPath();
    points.forEach(([x, y], i) => {
      const px = frame.ox + frame.s * x;
      const py = frame.oy - frame.s * y;
      if (i === 0) ctx.moveTo(px, py);
      else ctx.lineTo(px, py);
    });
    ctx.closePath();
  }

  // the quarter of polygon `p` at its corner i: corner, edge midpoints, centroid
  function quarter(p, i) {
    const m = p.length;
    const c = p.reduce((a, q) => [a[0] + q[0] / m, a[1] + q[1] / m], [0, 0]);
    const mid = (a, b) => [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2];
    return [p[i], mid(p[i], p[(i + 1) % m]), c, mid(p[(i + m - 1) % m], p[i])];
  }

  function drawMap() {
    const v = state.views;
    const data = v.cache.get(v.want) || v.cache.get(v.drawn);
    const mesh = v.mesh;
    if (!mesh || !data) return;
    const canvas = $("map");
    const dpr = sizeMap(canvas, mesh);
    const name = $("field-select").value;
    const info = fieldInfo(name);
    const where = $("field-where").value;
    const scale = Math.max(0, Number($("disp-scale").value) || 0);
    const perGauss = where === "gauss" && data.gauss[name] !== undefined;
    const values = (perGauss ? data.gauss : data.element)[name] || [];
    const [lo, hi] = colourRange(data, name, perGauss, values);
    const colour = info.kind === "category" ? categoryColour : (x) => (x === null ? NO_VALUE : colourOf(hi > lo ? (x - lo) / (hi - lo) : 0.5));
    const xy = deformed(mesh, data.u, scale);
    const frame = mapFrame(canvas, mesh, xy);
    v.frame = frame;
    v.xy = xy;
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = MAP_BACKGROUND;
    ctx.fillRect(0, 0, ...cssSize(canvas));
    const per = mesh.gauss_per_element;
    ctx.lineWidth = 0.5;
    mesh.outline.forEach((corners, e) => {
      const p = corners.map((n) => xy[n]);
      const order = mesh.quarters[e];
      if (perGauss && order) {
        order.forEach((corner, j) => {
          polygon(ctx, frame, quarter(p, corner));
          ctx.fillStyle = ctx.strokeStyle = colour(values[e * per + j]);
          ctx.fill();
          ctx.stroke(); // closes the hairline gaps between the quarters
        });
      } else {
        // one colour per element: the server's value per element (the mean, the largest
        // for status and RVE iterations), not a mean of category codes
        const x = perGauss ? elementValue(data, name, info, values, e, per) : values[e];
        polygon(ctx, frame, p);
        ctx.fillStyle = colour(x);
        ctx.fill();
      }
    });
    ctx.strokeStyle = "#39414f";
    ctx.lineWidth = mesh.outline.length > 200 ? 0.4 : 1;
    for (const corners of mesh.outline) {
      polygon(ctx, frame, corners.map((n) => xy[n]));
      ctx.stroke();
    }
    if (v.point !== null) markPoint(ctx, frame, mesh, data.u, scale);
    drawLegend(info, lo, hi, values);
    noteDrawn(canvas, data, name);
  }

  // the colours' range: the drawn step's, or the newest step's, so that scrubbing shows
  // the field grow; values beyond it are clamped. The newest step is fetched first (the
  // slider starts there) and kept; one not fetched yet (a running job's new step) is
  // asked for, this step's range used meanwhile: the legend says which range it is
  function colourRange(data, name, perGauss, values) {
    const v = state.views;
    const k = v.steps.length - 1;
    const newest = v.cache.get(k);
    if ($("field-range").value !== "newest") {
      rangeNote("step " + data.step + "'s range", data.step);
      return range(values);
    }
    if (!newest) {
      fetchNewest(v, k);
      rangeNote("step " + data.step + "'s range (the newest step's is being fetched)", data.step);
      return range(values);
    }
    rangeNote("the newest step's range (step " + k + ")", k);
    return range((perGauss ? newest.gauss : newest.element)[name] || values);
  }

  function rangeNote(text, step) {
    $("legend-range").textContent = text;
    $("legend-range").dataset.step = String(step);
  }

  // the newest step's fields for its range, beside the slider's requests; drawn again
  async function fetchNewest(v, k) {
    if (v.newestLoading === k) return;
    v.newestLoading = k;
    try {
      const answer = await askStep(v, k);
      if (v !== state.views) return;
      if (answer.status === 200) keep(v, k, answer.data);
      else newestFailed(v, k, answer);
    } finally {
      if (v.newestLoading === k) v.newestLoading = -1;
    }
    if (v === state.views && v.cache.has(k)) drawSoon();
  }

  // the legend no longer says the newest step is being fetched (the next draw asks again)
  function newestFailed(v, k, answer) {
    if ($("field-range").value !== "newest" || v.cache.has(k) || v.drawn < 0) return;
    rangeNote("step " + v.drawn + "'s range (the newest step's was not given: " + problem(answer) + ")", v.drawn);
  }

  // an element without quarters drawn per Gauss point: the API's element block; without
  // it, its points' largest for a category (a code's mean is another category) or mean
  function elementValue(data, name, info, values, e, per) {
    const block = data.element && data.element[name];
    if (block && e < block.length) return block[e];
    const ok = values.slice(e * per, (e + 1) * per).filter((x) => x !== null && Number.isFinite(x));
    if (!ok.length) return null;
    return info.kind === "category" ? Math.max(...ok) : ok.reduce((a, b) => a + b, 0) / ok.length;
  }

  // the data attributes and performance marks a test or bench/bench_dashboard.py reads
  function noteDrawn(canvas, data, name) {
    const v = state.views;
    const now = performance.now();
    const moved = v.drawn !== data.step;
    v.drawn = data.step;
    if (moved) trim(v);
    canvas.dataset.step = String(data.step);
    canvas.dataset.field = name;
    canvas.dataset.draws = String(Number(canvas.dataset.draws || 0) + 1);
    if (v.movedAt) canvas.dataset.drawnMs = (now - v.movedAt).toFixed(1);
    if (v.first) {
      v.first = false;
      canvas.dataset.firstMs = (now - v.selectedAt).toFixed(1);
      performance.mark("fe2dem-map-first");
    }
    performance.mark("fe2dem-map-drawn");
  }

  function drawLegend(info, lo, hi, values) {
    $("legend-label").textContent = info.label || info.name;
    const category = info.kind === "category";
    $("colorbar-box").hidden = category;
    $("legend-range").hidden = category;
    const list = $("categories");
    list.replaceChildren();
    if (category) {
      const counts = new Map();
      for (const x of values) counts.set(x, (counts.get(x) || 0) + 1);
      for (const [code, name] of Object.entries(info.categories || {})) {
        const li = document.createElement("li");
        li.dataset.code = code;
        const swatch = document.createElement("span");
        swatch.className = "swatch";
        swatch.style.backgroundColor = categoryColour(Number(code));
        li.append(swatch, name + " (" + (counts.get(Number(code)) || 0) + ")");
        list.appendChild(li);
      }
      return;
    }
    $("legend-min").textContent = fmt(lo, 3);
    $("legend-max").textContent = fmt(hi, 3);
    const bar = $("colorbar");
    const ctx = bar.getContext("2d");
    for (let y = 0; y < bar.height; y++) {
      ctx.fillStyle = colourOf(1 - y / (bar.height - 1));
      ctx.fillRect(0, y, bar.width, 1);
    }
  }

  // the shape functions N_a at the Gauss points of the element kinds the server has
  // (macro_server/fe/element_types.py: node and point order as there); per kind, per point
  const QUAD4_G = 1 / Math.sqrt(3);
  const QUAD4_XI = [[-1, -1], [1, -1], [1, 1], [-1, 1]];
  const SHAPE_AT_GAUSS = {
    quad4: [[-QUAD4_G, -QUAD4_G], [QUAD4_G, -QUAD4_G], [QUAD4_G, QUAD4_G], [-QUAD4_G, QUAD4_G]].map(([x, y]) =>
      QUAD4_XI.map(([a, b]) => 0.25 * (1 + a * x) * (1 + b * y))
    ),
    tri3: [[1 / 3, 1 / 3, 1 / 3]],
  };

  // a Gauss point's deformed position: its reference one moved by its element's node
  // displacements interpolated by the shape functions (exact: the element's own map);
  // an unknown kind, by inverse squared distance (near enough to mark and to pick)
  function gaussAt(mesh, g, u, scale) {
    const per = mesh.gauss_per_element;
    const e = Math.floor(g / per);
    const [gx, gy] = mesh.gauss[g];
    const table = SHAPE_AT_GAUSS[mesh.kind];
    const nodes = mesh.outline[e];
    if (table && table.length === per && table[g % per].length === nodes.length) {
      const N = table[g % per];
      let [ux, uy] = [0, 0];
      nodes.forEach((n, a) => {
        ux += N[a] * u[n][0];
        uy += N[a] * u[n][1];
      });
      return [gx + scale * ux, gy + scale * uy];
    }
    let [wx, wy, sum] = [0, 0, 0];
    for (const n of mesh.outline[e]) {
      const w = 1 / ((mesh.nodes[n][0] - gx) ** 2 + (mesh.nodes[n][1] - gy) ** 2 + 1e-30);
      wx += w * u[n][0];
      wy += w * u[n][1];
      sum += w;
    }
    return [gx + (scale * wx) / sum, gy + (scale * wy) / sum];
  }

  function markPoint(ctx, frame, mesh, u, scale) {
    const g = state.views.point;
    const e = Math.floor(g / mesh.gauss_per_element);
    const xy = state.views.xy;
    polygon(ctx, frame, mesh.outline[e].map((n) => xy[n]));
    ctx.strokeStyle = "#d7301f";
    ctx.lineWidth = 2;
    ctx.stroke();
    const [x, y] = gaussAt(mesh, g, u, scale);
    ctx.beginPath();
    ctx.arc(frame.ox + frame.s * x, frame.oy - frame.s * y, 5, 0, 2 * Math.PI);
    ctx.fillStyle = "#ffffff";
    ctx.fill();
    ctx.stroke();
  }

  function inside(point, poly) {
    let hit = false;
    for (let i = 0, j = poly.length - 1; i < poly.length; j = i++) {
      const [xi, yi] = poly[i];
      const [xj, yj] = poly[j];
      if (yi > point[1] !== yj > point[1] && point[0] < ((xj - xi) * (point[1] - yi)) / (yj - yi) + xi) hit = !hit;
    }
    return hit;
  }

  // a click on the map: the element under it (as drawn), its Gauss point nearest to it
  function pick(event) {
    const v = state.views;
    const data = v.cache.get(v.drawn);
    if (!v.frame || !data) return null;
    const canvas = $("map");
    const box = canvas.getBoundingClientRect();
    // CSS pixels of the drawing, from the content box's corner (inside the border)
    const [W, H] = cssSize(canvas);
    const px = ((event.clientX - box.left - canvas.clientLeft) * W) / canvas.clientWidth;
    const py = ((event.clientY - box.top - canvas.clientTop) * H) / canvas.clientHeight;
    const at = [(px - v.frame.ox) / v.frame.s, (v.frame.oy - py) / v.frame.s];
    const mesh = v.mesh;
    const e = mesh.outline.findIndex((corners) => inside(at, corners.map((n) => v.xy[n])));
    if (e < 0) return null;
    const scale = Math.max(0, Number($("disp-scale").value) || 0);
    let best = null;
    let dist = Infinity;
    for (let j = 0; j < mesh.gauss_per_element; j++) {
      const g = e * mesh.gauss_per_element + j;
      const [x, y] = gaussAt(mesh, g, data.u, scale);
      const d = (x - at[0]) ** 2 + (y - at[1]) ** 2;
      if (d < dist) [best, dist] = [g, d];
    }
    return best;
  }

  $("map").addEventListener("click", (event) => {
    const g = pick(event);
    if (g !== null) selectPoint(g);
  });

  // ---- one Gauss point
  function selectPoint(g) {
    const v = state.views;
    v.point = g;
    v.path = null;
    v.rveKey = "";
    const e = Math.floor(g / v.mesh.gauss_per_element);
    $("point-section").hidden = false;
    $("point-label").textContent = g + " (element " + e + ")";
    $("point-section").dataset.point = String(g);
    drawMap();
    loadPath(state.selected, v);
    const job = state.jobs.find((j) => j.id === state.selected);
    // a job without RVEs: its note, not a 404 in the console
    v.rveless = Boolean(job && job.material && job.material !== "rve");
    if (v.rveless) noRve("job " + job.id + " has no RVEs (material " + job.material + ")", v.want);
    else loadRve();
  }

  // answers may come out of order (one per accepted step while the job runs): only the
  // newest request's is drawn
  async function loadPath(id, v) {
    const g = v.point;
    const asked = ++v.pathAsked;
    const answer = await api("GET", jobUrl(id, "/gauss/" + g));
    if (v !== state.views || v.point !== g || asked !== v.pathAsked) return;
    if (answer.status !== 200) {
      $("path-axes").textContent = problem(answer);
      return;
    }
    v.path = answer.data;
    drawPath(answer.data);
  }

  const STEP_INCRS = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000];
  const PATH_SERIES = [
    ["sigma_xx", "σxx", "#1f5fbf"],
    ["sigma_yy", "σyy", "#41ab5d"],
    ["sigma_xy", "σxy", "#f0a202"],
    ["pressure", "p", "#7a0177"],
    ["q", "q", "#d7301f"],
  ];

  function drawPath(path) {
    const box = $("path-chart");
    const kind = $("path-kind").value;
    box.dataset.points = String(path.steps.length);
    box.dataset.kind = kind;
    const where = " (" + path.steps.length + " steps; at X = " + fmt(path.x, 3) + ", Y = " + fmt(path.y, 3) + ")";
    $("path-axes").textContent = (kind === "qp" ? "q against p" : "Cauchy stress and p, q against the step") + where;
    if (!window.uPlot) return;
    const v = state.views;
    const data = kind === "qp" ? qpData(path) : [path.steps, ...PATH_SERIES.map(([key]) => path[key] || path.steps.map(() => null))];
    if (v.pathChart && v.pathChart.fe2demKind === kind) {
      v.pathChart.setData(data);
      return;
    }
    if (v.pathChart) v.pathChart.destroy();
    v.pathChart = new window.uPlot(kind === "qp" ? qpOptions() : stepOptions(), data, box);
    v.pathChart.fe2demKind = kind;
  }

  function stepOptions() {
    return {
      width: 560,
      height: 320,
      scales: { x: { time: false } },
      axes: [
        { label: "step", values: ticks, incrs: STEP_INCRS }, // whole steps only
        { label: "stress", values: ticks, size: 70 },
      ],
      series: [{ label: "step" }, ...PATH_SERIES.map(([, label, stroke]) => ({ label: label, stroke: stroke, width: 2 }))],
    };
  }

  // q against p: the path in step order, not sorted by p (uPlot's mode 2, x and y per
  // series); the steps with a null p or q left out
  function qpData(path) {
    const keep = path.steps.map((_, k) => k).filter((k) => Number.isFinite(path.pressure[k]) && Number.isFinite(path.q[k]));
    return [null, [keep.map((k) => path.pressure[k]), keep.map((k) => path.q[k])]];
  }

  function qpOptions() {
    return {
      mode: 2,
      width: 560,
      height: 320,
      scales: { x: { time: false } },
      axes: [{ label: "p", values: ticks }, { label: "q", values: ticks, size: 70 }],
      series: [
        {},
        {
          label: "q–p",
          stroke: "#d7301f",
          width: 2,
          paths: window.uPlot.paths.linear(),
          facets: [{ scale: "x", auto: true }, { scale: "y", auto: true }],
        },
      ],
      legend: { show: false },
    };
  }

  $("path-kind").addEventListener("input", () => {
    const v = state.views;
    if (v.path) drawPath(v.path);
  });

  // the RVE of the selected point at the map's step; one request at a time, the newest
  // wish after it. One not given is asked again: at once on the next refresh or step, and
  // after VIEWS_RETRY_MS when the service may come back (status 0 while it restarts, a 409
  // or a 5xx), not in a loop
  async function loadRve() {
    const v = state.views;
    const key = v.point + "@" + v.want;
    if (key === v.rveKey || v.rveLoading) return;
    v.rveLoading = true;
    v.rveKey = key;
    const [g, k] = [v.point, v.want];
    let status = 200;
    try {
      const answer = await api("GET", jobUrl(state.selected, "/rve/" + g + "?step=" + k));
      if (v !== state.views) return;
      status = answer.status;
      // the point or the step changed while it was fetched: not this answer, the newest
      // wish's (asked for below)
      if (v.point === g && v.want === k) {
        if (answer.status === 200) drawRve(answer.data, g);
        else noRve(problem(answer), k);
      }
    } finally {
      v.rveLoading = false;
    }
    if (v !== state.views) return;
    if (v.point + "@" + v.want !== v.rveKey) loadRve(); // the newest wish
    else if (status !== 200) {
      v.rveKey = ""; // this point and step not shown: the key lets them be asked again
      if (status === 0 || status === 409 || status >= 500) setTimeout(() => retryRve(v, key), VIEWS_RETRY_MS);
    }
  }

  function retryRve(v, key) {
    if (v === state.views && v.rveKey === "" && v.point + "@" + v.want === key) loadRve();
  }

  function noRve(message, k) {
    const canvas = $("rve");
    canvas.hidden = true;
    canvas.dataset.particles = "0";
    canvas.dataset.step = String(k);
    $("rve-note").textContent = message;
  }

  function rveFrame(canvas, snap) {
    const h = snap.cell;
    const corners = [[0, 0], [h[0][0], h[1][0]], [h[0][0] + h[0][1], h[1][0] + h[1][1]], [h[0][1], h[1][1]]];
    const p = snap.particles;
    const n = corners.length; // the cell's corners, then the particles with their extent
    const points = corners.concat(p.x.map((x, i) => [x, p.y[i]]));
    const box = boundsOf(points, (i) => (i < n ? 0 : Math.max(p.a[i - n], p.b[i - n])));
    return Object.assign(fitBox(canvas, box, 8), { corners: corners });
  }

  // particles (frame particles in amber), contact force chains (width ∝ normal force),
  // the current cell dashed; drawn in world units through the canvas transform (y up)
  function drawRve(snap, g) {
    const canvas = $("rve");
    canvas.hidden = false;
    const dpr = fitCanvas(canvas, RVE_SIZE, RVE_SIZE);
    const ctx = canvas.getContext("2d");
    const f = rveFrame(canvas, snap);
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = MAP_BACKGROUND;
    ctx.fillRect(0, 0, RVE_SIZE, RVE_SIZE);
    ctx.setTransform(dpr * f.s, 0, 0, -dpr * f.s, dpr * f.ox, dpr * f.oy);
    const px = 1 / f.s; // one CSS pixel in world units
    const p = snap.particles;
    const framed = new Set(snap.frame ? snap.frame.particles : []);
    ctx.lineWidth = px;
    ctx.strokeStyle = "#7d8696";
    for (let i = 0; i < p.x.length; i++) {
      ctx.beginPath();
      ctx.ellipse(p.x[i], p.y[i], p.a[i], p.b[i], p.theta[i] || 0, 0, 2 * Math.PI);
      ctx.fillStyle = framed.has(i) ? "#f2c14e" : "#dfe3ea";
      ctx.fill();
      ctx.stroke();
    }
    const c = snap.contacts;
    const fmax = largest(c.fn);
    let chains = 0;
    ctx.strokeStyle = "#b3261e";
    ctx.lineCap = "round";
    for (let i = 0; i < c.fn.length; i++) {
      if (!(c.fn[i] > 0) || !(fmax > 0)) continue;
      ctx.lineWidth = px * Math.max(0.5, (6 * c.fn[i]) / fmax);
      ctx.beginPath();
      ctx.moveTo(c.x0[i], c.y0[i]);
      ctx.lineTo(c.x1[i], c.y1[i]);
      ctx.stroke();
      chains++;
    }
    ctx.setLineDash([6 * px, 4 * px]);
    ctx.lineWidth = 1.5 * px;
    ctx.strokeStyle = "#243049";
    ctx.beginPath();
    f.corners.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
    ctx.closePath();
    ctx.stroke();
    ctx.setLineDash([]);
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    canvas.dataset.particles = String(p.x.length);
    canvas.dataset.contacts = String(chains);
    canvas.dataset.shape = snap.shape;
    canvas.dataset.framed = String(framed.size);
    canvas.dataset.step = String(snap.step);
    canvas.dataset.point = String(g);
    const s = snap.sigma;
    $("rve-note").textContent =
      p.x.length + " " + (snap.shape === "ellipse" ? "ellipses" : "disks") + ", " + chains + " force chains (width ∝ normal force)" +
      (snap.frame ? ", frame " + snap.frame.constraint + " (amber)" : "") + "; step " + snap.step + ", λ = " + fmt(snap.load, 4) +
      "; σ = [" + fmt(s[0][0], 3) + ", " + fmt(s[0][1], 3) + "; " + fmt(s[1][0], 3) + ", " + fmt(s[1][1], 3) + "] (" + snap.source + ")";
  }

  // the largest finite value, 0 if none (a loop: spreading an RVE's hundred thousand
  // contacts into Math.max's arguments overflows the stack, a RangeError)
  function largest(xs) {
    let most = 0;
    for (const x of xs) if (Number.isFinite(x) && x > most) most = x;
    return most;
  }

  // ---- the solver messages
  async function loadMessages(id) {
    const answer = await api("GET", jobUrl(id, "/messages"));
    if (id !== state.selected || answer.status !== 200) return;
    const list = $("messages");
    const messages = answer.data.messages;
    list.replaceChildren();
    for (const m of messages) {
      const li = document.createElement("li");
      li.className = "msg-" + m.kind;
      li.dataset.step = String(m.step);
      li.dataset.kind = m.kind;
      li.value = m.step;
      li.textContent = m.kind + " at λ = " + fmt(m.load, 4) + (m.text ? ": " + m.text : "");
      list.appendChild(li);
    }
    list.dataset.count = String(messages.length);
    list.scrollTop = list.scrollHeight; // the newest in view
  }

  const MAP_HINT = "Click an element: its Gauss point nearest to the click is shown below.";

  function resetViews() {
    if (state.views.pathChart) state.views.pathChart.destroy();
    state.views = newViews();
    $("map-section").hidden = true;
    $("point-section").hidden = true;
    $("messages").replaceChildren();
    $("messages").dataset.count = "0";
    $("solver-live").textContent = "";
    $("map-message").textContent = MAP_HINT;
    $("step-slider").max = "0";
    $("step-slider").value = "0";
    $("map").dataset.step = "-1";
    $("path-chart").replaceChildren();
    $("rve").dataset.particles = "0";
    $("rve").dataset.step = "-1";
  }

  // the markers of the curve: per load CSV row (its step) the rejected attempts before it
  function rejectedAt(step) {
    const s = state.views.steps[step];
    return s ? s.rejected || 0 : 0;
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
    if (id === state.selected && answer.data.files.some((f) => f.path === "fields/mesh.h5")) {
      state.views.meshListed = true;
      maybeRefreshViews(job);
    }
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

  // for the tests and the bench: the state, the cache's bound, the colour maps
  window.fe2demDashboard = {
    state: state, limits: LIMITS, viridis: VIRIDIS, colourOf: colourOf, categoryColour: categoryColour, gaussAt: gaussAt,
  };
  boot();
})();
