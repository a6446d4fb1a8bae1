// #/experiments/<id> : metadata, the job's stages, its runs, and the results of the run shown
// (the newest succeeded by default): the 3D viewer, the figures, the fitted coefficients and
// the downloads; a delete button that asks first.

import { ApiError, download, finished, getJson, objectUrl, request } from "./api.js";
import { h, num, qualityBadge, sleep, status } from "./dom.js";
import { createViewer } from "./viewer.js";

const POLL_MS = 700;
const FIGURES = [
  ["trajectory", "Measured and fitted tip trajectory"],
  ["shape", "Front and top views: rest and final shape, measured tips"],
  ["sequence", "Shape sequence"],
];
const MESHES = ["final.stl", "final.glb", "animated.glb", "rest.stl"];

export async function experimentView(main, signal, id) {
  const problem = h("p", { class: "error", role: "alert" });
  main.append(h("p", {}, h("a", { href: "#/" }, "← Experiments")), problem);
  let experiment;
  try {
    experiment = await getJson(`/experiments/${id}`, { signal });
  } catch (error) {
    if (!signal.aborted) problem.textContent = message(error);
    return;
  }
  const stages = h("section", { id: "stages" });
  const runs = h("section", { id: "runs" });
  const results = h("section", { id: "results" });
  main.append(
    h("h1", {}, experiment.label || experiment.experiment_id),
    deleteButton(experiment, problem),
    metadataList(experiment),
    h(
      "details",
      {},
      h("summary", {}, "Metadata as uploaded"),
      h("pre", { class: "json" }, JSON.stringify(experiment.metadata, null, 2)),
    ),
    h("h2", {}, "Stages"),
    stages,
    runs,
    results,
  );
  if (!experiment.latest_job_id) {
    stages.append(h("p", { class: "note" }, "No job has run."));
    return;
  }
  let job;
  try {
    job = await followJob(experiment.latest_job_id, stages, signal);
  } catch (error) {
    if (!signal.aborted) problem.textContent = message(error);
    return;
  }
  if (job.status !== "succeeded")
    results.append(h("p", { class: "error" }, `The job failed: ${job.error ?? "see its stages"}`));
  // the results are the newest succeeded run's, an older one's when the newest failed
  const fresh = await getJson(`/experiments/${id}`, { signal }).catch(() => experiment);
  refreshQuality(id, signal);
  if (!fresh.results_job_id) return;
  const shown = h("div", { id: "shown-run" });
  results.append(shown);
  const show = (run) => {
    shown.replaceChildren();
    showResults(shown, experiment, run, signal);
    for (const row of runs.querySelectorAll("tr[data-job-id]"))
      row.dataset.shown = String(row.dataset.jobId === run);
  };
  listRuns(runs, id, show, signal).then(() => show(fresh.results_job_id));
}

/** Delete the experiment, after the user confirms; then back to the list. */
function deleteButton(experiment, problem) {
  const button = h("button", { type: "button", id: "delete-experiment", class: "danger" }, "Delete");
  button.addEventListener("click", async () => {
    const name = experiment.label || experiment.experiment_id;
    const sure = window.confirm(
      `Delete the experiment “${name}” with all its runs and results? This cannot be undone.`,
    );
    if (!sure) return;
    try {
      await request(`/experiments/${experiment.experiment_id}`, { method: "DELETE" });
      window.location.hash = "#/";
    } catch (error) {
      problem.textContent = message(error);
    }
  });
  return h("p", {}, button);
}

/** Every run of the experiment, each with a button that shows its results. */
async function listRuns(into, id, show, signal) {
  let runs;
  try {
    runs = await getJson(`/experiments/${id}/runs`, { signal });
  } catch (error) {
    if (!signal.aborted) into.replaceChildren(h("p", { class: "error" }, message(error)));
    return;
  }
  const row = (run) => {
    const button = h("button", { type: "button" }, "Show");
    button.disabled = run.status !== "succeeded" || run.kind !== "run";
    button.addEventListener("click", () => show(run.job_id));
    return h(
      "tr",
      { dataset: { jobId: run.job_id, current: String(run.current) } },
      h("td", {}, h("code", {}, run.job_id.slice(0, 8))),
      h("td", {}, run.kind + (run.imported ? " (imported track)" : "")),
      h("td", {}, status(run.status)),
      h("td", {}, run.quality ? qualityBadge(run.quality) : "–"),
      h("td", {}, h("code", {}, JSON.stringify(run.params))),
      h("td", {}, new Date(run.created_at).toLocaleString()),
      h("td", {}, run.current ? "default " : "", button),
    );
  };
  into.replaceChildren(
    h("h2", {}, "Runs"),
    h(
      "p",
      { class: "note" },
      "The results below are of the highlighted run; the models and comparisons use the default.",
    ),
    h(
      "table",
      { id: "runs-table" },
      h(
        "thead",
        {},
        h(
          "tr",
          {},
          ["Run", "Kind", "Status", "Quality", "Params", "Made", ""].map((t) => h("th", {}, t)),
        ),
      ),
      h("tbody", {}, runs.map(row)),
    ),
  );
}

/** ``path`` of the results of ``run``. */
const ofRun = (path, run) => `${path}${path.includes("?") ? "&" : "?"}run=${run}`;

const message = (error) => (error instanceof ApiError ? error.detail : String(error));

function metadataList(experiment) {
  const actuator = experiment.metadata.actuator ?? {};
  const rows = [
    ["Experiment", experiment.experiment_id],
    ["Outer diameter", `${num(experiment.outer_diameter_mm, 2)} mm`],
    ["Voltage", `${num(experiment.voltage_v, 2)} V`],
    ["Width × thickness", `${num(actuator.width_mm, 2)} × ${num(actuator.thickness_mm, 2)} mm`],
    ["Coils, handedness", `${actuator.coils ?? 3}, ${actuator.handedness ?? "left"}`],
    [
      "Cameras",
      experiment.metadata.calibration_id
        ? `calibration ${experiment.metadata.calibration_id}`
        : "in the metadata",
    ],
    ["Tracking", experiment.metadata.tracking?.method ?? "marker"],
    ["Created", new Date(experiment.created_at).toLocaleString()],
  ];
  const statusCell = h("dd", { id: "experiment-status" }, status(experiment.status));
  return h(
    "dl",
    { class: "meta" },
    rows.map(([term, value]) => [h("dt", {}, term), h("dd", {}, value)]),
    h("dt", {}, "Status"),
    statusCell,
    h("dt", {}, "Quality"),
    h("dd", { id: "experiment-quality" }, qualityDetails(experiment.quality)),
  );
}

/** The newest succeeded run's quality: its badge, and why a failed run failed. */
function qualityDetails(quality) {
  if (!quality) return h("span", { class: "note" }, "no run has succeeded yet");
  return [
    qualityBadge(quality),
    quality.passed
      ? null
      : [
          h("ul", { class: "quality-reasons" }, quality.reasons.map((r) => h("li", {}, r))),
          h(
            "p",
            { class: "note" },
            "Left out of the models and comparisons (include_failed=true uses it).",
          ),
        ],
  ];
}

/** Show the quality of the run that has just succeeded. */
async function refreshQuality(id, signal) {
  try {
    const experiment = await getJson(`/experiments/${id}`, { signal });
    document
      .getElementById("experiment-quality")
      ?.replaceWith(h("dd", { id: "experiment-quality" }, qualityDetails(experiment.quality)));
  } catch {
    // the badge stays as it was; the page's other parts report what is wrong
  }
}

/** Show the job's stages, refreshed until it is finished; the finished job. */
async function followJob(jobId, into, signal) {
  for (;;) {
    const job = await getJson(`/jobs/${jobId}`, { signal });
    into.replaceChildren(stagesTable(job));
    document.getElementById("experiment-status")?.replaceChildren(status(job.status));
    if (finished(job.status)) return job;
    await sleep(POLL_MS, signal);
  }
}

function stagesTable(job) {
  return h(
    "table",
    { dataset: { jobStatus: job.status } },
    h(
      "thead",
      {},
      h(
        "tr",
        {},
        ["Stage", "Version", "Status", "Progress", "Cache hit", "Took", "Error"].map((t) =>
          h("th", {}, t),
        ),
      ),
    ),
    h(
      "tbody",
      {},
      job.stages.map((stage) =>
        h(
          "tr",
          {},
          h("td", {}, stage.name),
          h("td", {}, stage.version),
          h("td", {}, status(stage.status)),
          h(
            "td",
            {},
            h("progress", { max: 1, value: stage.progress }),
            h("span", { class: "progress-text" }, `${Math.round(stage.progress * 100)} %`),
          ),
          h("td", {}, stage.cache_hit ? "yes" : "no"),
          h("td", {}, took(stage)),
          h("td", { class: "error" }, stage.error ?? ""),
        ),
      ),
    ),
  );
}

function took(stage) {
  if (!stage.started_at || !stage.finished_at) return "";
  return `${num((Date.parse(stage.finished_at) - Date.parse(stage.started_at)) / 1000, 2)} s`;
}

function showResults(into, experiment, run, signal) {
  const id = experiment.experiment_id;
  const viewer = h(
    "div",
    { class: "viewer", id: "viewer" },
    h("p", { class: "note" }, "Loading the 3D view…"),
  );
  const figures = h("div", { class: "figures" });
  const fit = h("div", { id: "fit" });
  into.append(
    h("p", { class: "note", id: "results-run" }, `Results of run ${run}.`),
    h("h2", {}, "3D view"),
    h(
      "p",
      { class: "note" },
      "animated.glb with the measured tips (red); drag to orbit, scroll to zoom.",
    ),
    viewer,
    h("h2", {}, "Downloads"),
    downloads(experiment, run),
    h("h2", {}, "Figures"),
    figures,
    h("h2", {}, "Fitted coefficients"),
    fit,
  );
  loadViewer(viewer, id, run, signal);
  for (const [name, caption] of FIGURES)
    figures.append(
      figure(ofRun(`/experiments/${id}/figures/${name}.png`, run), name, caption, signal),
    );
  loadFit(fit, id, run, signal);
}

async function loadViewer(into, id, run, signal) {
  try {
    const [glb, track] = await Promise.all([
      request(ofRun(`/experiments/${id}/meshes/animated.glb`, run), { signal }).then((r) =>
        r.arrayBuffer(),
      ),
      getJson(ofRun(`/experiments/${id}/track`, run), { signal }),
    ]);
    into.replaceChildren();
    await createViewer(into, glb, track.frames, signal);
  } catch (error) {
    if (!signal.aborted) {
      into.dataset.state = "error";
      into.replaceChildren(
        h("p", { class: "error" }, `The 3D view could not be shown: ${message(error)}`),
      );
    }
  }
}

function downloads(experiment, run) {
  const id = experiment.experiment_id;
  const items = [
    ...MESHES.map((name) => [name, ofRun(`/experiments/${id}/meshes/${name}`, run), name]),
    ["record.mcap", ofRun(`/experiments/${id}/record.mcap`, run), "record.mcap"],
    ["track.csv", ofRun(`/experiments/${id}/track?format=csv`, run), "track.csv"],
  ];
  return h(
    "ul",
    { class: "downloads", id: "downloads" },
    items.map(([text, path, filename]) => {
      const problem = h("span", { class: "error" });
      const link = h("a", { href: "#", dataset: { download: filename } }, text);
      link.addEventListener("click", async (event) => {
        event.preventDefault();
        problem.textContent = "";
        try {
          await download(path, filename);
        } catch (error) {
          problem.textContent = ` ${message(error)}`;
        }
      });
      return h("li", {}, link, problem);
    }),
  );
}

/** A figure of the API as an image (fetched with the token), or why it is not there. */
export function figure(path, name, caption, signal) {
  const element = h(
    "figure",
    { dataset: { figure: name, state: "loading" } },
    h("figcaption", {}, caption),
  );
  objectUrl(path, { signal }).then(
    (url) => {
      const image = h("img", { alt: caption, src: url });
      image.addEventListener("load", () => (element.dataset.state = "loaded"), { once: true });
      image.addEventListener("error", () => (element.dataset.state = "error"), { once: true });
      signal.addEventListener("abort", () => URL.revokeObjectURL(url), { once: true });
      // full size in a tab of its own: the object URL is of this page's origin
      element.prepend(h("a", { href: url, target: "_blank", rel: "noopener" }, image));
    },
    (error) => {
      if (signal.aborted) return;
      const missing = error instanceof ApiError && error.status === 404;
      element.dataset.state = missing ? "missing" : "error";
      element.prepend(
        h(
          "p",
          { class: "note placeholder" },
          missing ? `This figure is not available (yet): ${error.detail}` : message(error),
        ),
      );
    },
  );
  return element;
}

async function loadFit(into, id, run, signal) {
  let fit;
  try {
    fit = await getJson(ofRun(`/experiments/${id}/fit`, run), { signal });
  } catch (error) {
    if (!signal.aborted) into.replaceChildren(h("p", { class: "error" }, message(error)));
    return;
  }
  const window_ = fit.window_s ?? [0, 0];
  into.append(
    h(
      "p",
      { class: "note" },
      `Degree ${fit.degree}, onset ${num(fit.onset_s, 3)} s, `,
      `window ${num(window_[0], 2)}–${num(window_[1], 2)} s after it; `,
      "coefficients from the constant term up, in τ = t − onset (s) and in u = τ/T.",
    ),
    h(
      "div",
      { class: "fit-tables" },
      ["x", "y", "z"].map((axis) => axisTable(fit, axis)),
    ),
  );
}

function axisTable(fit, axis) {
  const s = fit.coefficients_s[axis];
  const u = fit.coefficients_u[axis];
  const ci = fit.ci95_s?.[axis] ?? [];
  return h(
    "table",
    { class: "fit", dataset: { axis } },
    h(
      "caption",
      {},
      `${axis.toUpperCase()}: RMSE ${num(fit.rmse_mm?.[axis], 4)} mm, R² ${num(fit.r2?.[axis], 4)}`,
    ),
    h(
      "thead",
      {},
      h(
        "tr",
        {},
        h("th", {}, "term"),
        h("th", { class: "num" }, "c (τ in s)"),
        h("th", { class: "num" }, "95 % CI"),
        h("th", { class: "num" }, "c (u)"),
      ),
    ),
    h(
      "tbody",
      {},
      s.map((c, n) =>
        h(
          "tr",
          {},
          h("td", {}, n === 0 ? "c0" : `c${n}·τ${n === 1 ? "" : superscript(n)}`),
          h("td", { class: "num" }, c.toPrecision(5)),
          h(
            "td",
            { class: "num" },
            ci[n] ? `[${ci[n][0].toPrecision(3)}, ${ci[n][1].toPrecision(3)}]` : "–",
          ),
          h("td", { class: "num" }, u[n].toPrecision(5)),
        ),
      ),
    ),
  );
}

const superscript = (n) => String(n).replace(/\d/g, (d) => "⁰¹²³⁴⁵⁶⁷⁸⁹"[d]);
