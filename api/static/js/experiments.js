// #/ : the experiments, with a live progress bar per unfinished job, and the upload form.

import { ApiError, finished, getAllPages, getJson, jobProgress, request } from "./api.js";
import { h, InputError, num, qualityBadge, sleep, status } from "./dom.js";
import { rigPoints } from "./rigpoints.js";

const POLL_MS = 700;

export function experimentsView(main, signal) {
  const body = h("tbody");
  const table = h(
    "table",
    { id: "experiments" },
    h(
      "thead",
      {},
      h(
        "tr",
        {},
        h("th", {}, "Label"),
        h("th", { class: "num" }, "Diameter (mm)"),
        h("th", { class: "num" }, "Voltage (V)"),
        h("th", {}, "Status"),
        h("th", {}, "Progress"),
        h("th", {}, "Quality"),
      ),
    ),
    body,
  );
  const problem = h("p", { class: "error", role: "alert" });
  const poller = { wake: null };
  main.append(
    h("h1", {}, "Experiments"),
    table,
    problem,
    h("h2", {}, "Upload an experiment"),
    uploadForm(() => poller.wake?.()),
  );
  poll(body, problem, poller, signal);
}

/** Refresh the table until every job is done; `poller.wake()` starts it again (an upload). */
async function poll(body, problem, poller, signal) {
  const rows = new Map(); // experiment id → row parts
  for (;;) {
    let active = false;
    try {
      // every page (the API lists 100 at a time, newest first), each shown as it arrives
      const experiments = await getAllPages("/experiments", {
        signal,
        onPage: (page) => {
          for (const experiment of page) {
            if (!rows.has(experiment.experiment_id)) {
              rows.set(experiment.experiment_id, makeRow(experiment));
            }
            body.append(rows.get(experiment.experiment_id).tr); // in the API's order
          }
        },
      });
      const listed = new Set(experiments.map((experiment) => experiment.experiment_id));
      for (const [id, row] of rows) {
        if (!listed.has(id)) {
          row.tr.remove(); // deleted meanwhile
          rows.delete(id);
        }
      }
      await Promise.all(
        experiments.map(async (experiment) => {
          const row = rows.get(experiment.experiment_id);
          let progress = experiment.status === "succeeded" ? 1 : 0;
          let state = experiment.status;
          if (!finished(state) && experiment.latest_job_id) {
            const job = await getJson(`/jobs/${experiment.latest_job_id}`, { signal });
            state = job.status;
            progress = jobProgress(job);
          }
          if (!finished(state) && state !== "none") active = true;
          // a job that finished since the listing: one more listing brings its quality
          if (state !== experiment.status) active = true;
          update(row, state, progress);
          showQuality(row, experiment.quality);
        }),
      );
      if (!experiments.length) body.replaceChildren(emptyRow());
      problem.textContent = "";
    } catch (error) {
      if (signal.aborted) return;
      problem.textContent = error instanceof ApiError ? error.detail : String(error);
      active = true; // try again: the service may be restarting
    }
    try {
      if (active) await sleep(POLL_MS, signal);
      else
        await new Promise((resolve, reject) => {
          poller.wake = resolve;
          signal.addEventListener("abort", () => reject(signal.reason), { once: true });
        });
    } catch {
      return; // the view was left
    }
  }
}

function emptyRow() {
  return h("tr", { class: "empty" }, h("td", { colspan: 6, class: "note" }, "No experiments yet."));
}

function makeRow(experiment) {
  const bar = h("progress", { max: 1, value: 0 });
  const text = h("span", { class: "progress-text" });
  const state = h("td", { class: "status-cell" });
  const quality = h("td", { class: "quality-cell" });
  const tr = h(
    "tr",
    { dataset: { experimentId: experiment.experiment_id } },
    h(
      "td",
      {},
      h(
        "a",
        { href: `#/experiments/${experiment.experiment_id}` },
        experiment.label || experiment.experiment_id,
      ),
    ),
    h("td", { class: "num" }, num(experiment.outer_diameter_mm, 2)),
    h("td", { class: "num" }, num(experiment.voltage_v, 2)),
    state,
    h("td", {}, bar, text),
    quality,
  );
  document.querySelector("#experiments tr.empty")?.remove();
  return { tr, bar, text, state, quality };
}

function update(row, state, progress) {
  row.tr.dataset.status = state;
  row.state.replaceChildren(status(state));
  row.bar.value = progress;
  row.text.textContent = `${Math.round(progress * 100)} %`;
}

/** The badge of the newest succeeded run's quality (its reasons on hover). */
function showQuality(row, quality) {
  row.tr.dataset.quality = quality ? (quality.passed ? "passed" : "failed") : "none";
  row.quality.replaceChildren(qualityBadge(quality));
}

// -- the upload form -------------------------------------------------------------------------

const ACTUATOR_FIELDS = [
  // name, label, required, placeholder (the API's default where it has one)
  ["outer_diameter_mm", "Outer diameter (mm)", true, "17"],
  ["inner_radius_mm", "Inner radius r1 (mm)", false, "1.5"],
  ["coils", "Coils l", false, "3"],
  ["width_mm", "Strip width (mm)", true, "1.0"],
  ["thickness_mm", "Strip thickness (mm)", false, "0.17"],
];

function numberInput(name, required, placeholder) {
  return h("input", { type: "number", step: "any", name, required, placeholder });
}

/** The upload form; `uploaded()` is called after the API accepted an experiment. */
function uploadForm(uploaded) {
  const problem = h("p", { class: "error", role: "alert", id: "upload-error" });
  const done = h("p", { class: "note", id: "upload-result" });
  const cameraFile = h("input", {
    type: "file",
    name: "cameras_file",
    accept: ".json,application/json",
  });
  const calibration = h("input", { type: "text", name: "calibration_id", size: 38 });
  const isoOffset = h("input", {
    type: "number",
    step: "any",
    name: "iso_offset_s",
    placeholder: "estimated",
  });
  const byFile = h("input", { type: "radio", name: "cameras_from", value: "file", checked: true });
  const byCalibration = h("input", { type: "radio", name: "cameras_from", value: "calibration" });
  const submit = h("button", { type: "submit" }, "Upload");

  const form = h(
    "form",
    { class: "panel", id: "upload-form" },
    h(
      "fieldset",
      {},
      h("legend", {}, "Videos"),
      h(
        "div",
        { class: "fields" },
        h(
          "label",
          {},
          "Side video",
          h("input", { type: "file", name: "side", accept: "video/*", required: true }),
        ),
        h(
          "label",
          {},
          "Iso video",
          h("input", { type: "file", name: "iso", accept: "video/*", required: true }),
        ),
      ),
    ),
    h(
      "fieldset",
      {},
      h("legend", {}, "Run"),
      h(
        "div",
        { class: "fields" },
        h("label", {}, "Label", h("input", { type: "text", name: "label", maxlength: 500 })),
        h("label", {}, "Voltage (V)", numberInput("voltage_v", true, "1.5")),
      ),
    ),
    h(
      "fieldset",
      {},
      h("legend", {}, "Actuator"),
      h(
        "div",
        { class: "fields" },
        ACTUATOR_FIELDS.map(([name, text, required, placeholder]) =>
          h("label", {}, text, numberInput(name, required, placeholder)),
        ),
        h(
          "label",
          {},
          "Handedness",
          h(
            "select",
            { name: "handedness" },
            h("option", { value: "left" }, "left"),
            h("option", { value: "right" }, "right"),
          ),
        ),
      ),
    ),
    h(
      "fieldset",
      {},
      h("legend", {}, "Cameras"),
      h(
        "div",
        { class: "fields" },
        h(
          "div",
          {},
          h("label", { class: "inline" }, byFile, "from a JSON file"),
          h(
            "label",
            {},
            "The cameras object of the metadata, or a whole metadata.json " +
              "(its cameras and tracking are used)",
            cameraFile,
          ),
        ),
        h(
          "div",
          {},
          h("label", { class: "inline" }, byCalibration, "from a calibration of the service"),
          h("label", {}, "Calibration id", calibration),
          h("label", {}, "Iso video offset (s)", isoOffset),
        ),
      ),
    ),
    submit,
    problem,
    done,
  );
  const rig = rigPoints(form); // the first frames, clicked: base_points_px, roi_px
  form.insertBefore(rig.element, submit);

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    problem.textContent = "";
    done.textContent = "";
    submit.disabled = true;
    try {
      const metadata = await rig.apply(await buildMetadata(form, byCalibration.checked));
      const data = new FormData();
      data.append("side", form.elements.side.files[0]);
      data.append("iso", form.elements.iso.files[0]);
      data.append("metadata", JSON.stringify(metadata));
      const created = await (await request("/experiments", { method: "POST", body: data })).json();
      done.replaceChildren(
        "Uploaded: ",
        h(
          "a",
          { href: `#/experiments/${created.experiment_id}` },
          metadata.label || created.experiment_id,
        ),
        ` (job ${created.job_id}).`,
      );
      form.elements.side.value = "";
      form.elements.iso.value = "";
      rig.reset();
      uploaded();
    } catch (error) {
      problem.textContent =
        error instanceof ApiError || error instanceof InputError ? error.message : String(error);
    } finally {
      submit.disabled = false;
    }
  });
  return form;
}

/** The metadata document (docs/rig-and-metadata.md) from the form's fields (left empty: the API's default). */
async function buildMetadata(form, fromCalibration) {
  const value = (name) => form.elements[name].value.trim();
  const number = (name) => (value(name) === "" ? undefined : Number(value(name)));
  const actuator = { handedness: value("handedness") };
  for (const [name] of ACTUATOR_FIELDS) actuator[name] = number(name);
  const metadata = { label: value("label"), actuator, voltage_v: number("voltage_v") };
  if (fromCalibration) {
    if (!value("calibration_id"))
      throw new InputError("give the calibration id, or choose a cameras file");
    metadata.calibration_id = value("calibration_id");
    if (number("iso_offset_s") !== undefined) metadata.iso_offset_s = number("iso_offset_s");
    return metadata;
  }
  const file = form.elements.cameras_file.files[0];
  if (!file) throw new InputError("choose a cameras JSON file, or give a calibration id");
  let document;
  try {
    document = JSON.parse(await file.text());
  } catch (error) {
    throw new InputError(`${file.name} is not JSON: ${error.message}`);
  }
  if (document && typeof document === "object" && "cameras" in document) {
    metadata.cameras = document.cameras;
    if (document.tracking !== undefined) metadata.tracking = document.tracking;
  } else if (document && typeof document === "object" && "side" in document && "iso" in document) {
    metadata.cameras = document;
  } else {
    throw new InputError(
      `${file.name} holds neither a cameras object (side, iso) nor a metadata document with one`,
    );
  }
  return metadata;
}
