// #/comparisons : per diameter and voltage, the runs' figures as mean ± sd with the 95 %
// interval, and the comparison figure.

import { ApiError, download, getJson } from "./api.js";
import { h, num } from "./dom.js";
import { figure } from "./experiment.js";

const QUANTITIES = [
  ["final_displacement_mm", "Final tip displacement (mm)", 3],
  ["final_height_mm", "Final height (mm)", 3],
  ["final_rotation_rad", "Final rotation (rad)", 3],
  ["t90_s", "t90 (s)", 3],
  ["fit_rmse_mm", "Fit RMSE (mm)", 4],
];

export async function comparisonsView(main, signal) {
  const problem = h("p", { class: "error", role: "alert" });
  const csv = h("a", { href: "#" }, "comparisons.csv");
  csv.addEventListener("click", (event) => {
    event.preventDefault();
    download("/comparisons?format=csv", "comparisons.csv").catch(
      (error) => (problem.textContent = text(error)),
    );
  });
  main.append(h("h1", {}, "Comparisons"), problem);
  let found, excluded;
  try {
    ({ comparisons: found, excluded = [] } = await getJson("/comparisons", { signal }));
  } catch (error) {
    if (!signal.aborted) problem.textContent = text(error);
    return;
  }
  if (!found.length) {
    main.append(h("p", { class: "note" }, "No fitted runs to compare yet."), ...leftOut(excluded));
    return;
  }
  main.append(
    h(
      "p",
      { class: "note" },
      "One row per diameter and voltage: mean ± sd over the runs, the 95 % interval of the " +
        "mean under it (Student t; none for a single run).",
    ),
    h("div", { class: "scroll" }, table(found)),
    ...leftOut(excluded),
    h("p", {}, "Download: ", csv),
    h("h2", {}, "Figure"),
    h(
      "div",
      { class: "figures" },
      figure("/comparisons/figure.png", "comparisons", "The diameters compared", signal),
    ),
  );
}

/**
 * The runs left out of the comparisons for failing the quality gates, with their reasons: a
 * section in a list to spread, empty when none was left out.
 */
function leftOut(excluded) {
  if (!excluded.length) return [];
  const item = (run) =>
    h(
      "li",
      { dataset: { experimentId: run.experiment_id } },
      h("a", { href: `#/experiments/${run.experiment_id}` }, run.label || run.experiment_id),
      ` (${num(run.outer_diameter_mm, 2)} mm, ${num(run.voltage_v, 2)} V): `,
      run.reasons.join("; "),
    );
  return [
    h(
      "section",
      { id: "excluded" },
      h("h2", {}, "Left out: failed the quality gates"),
      h("ul", {}, excluded.map(item)),
    ),
  ];
}

const text = (error) => (error instanceof ApiError ? error.detail : String(error));
const spread = (s, digits) =>
  s == null
    ? "–"
    : s.sd == null
      ? num(s.mean, digits)
      : [
          `${num(s.mean, digits)} ± ${num(s.sd, digits)}`,
          h("br"),
          h("span", { class: "note" }, `[${num(s.ci95[0], digits)}, ${num(s.ci95[1], digits)}]`),
        ];

function table(found) {
  return h(
    "table",
    { id: "comparisons" },
    h(
      "thead",
      {},
      h(
        "tr",
        {},
        h("th", { class: "num" }, "Diameter (mm)"),
        h("th", { class: "num" }, "Voltage (V)"),
        h("th", { class: "num" }, "n"),
        QUANTITIES.map(([, label]) => h("th", { class: "num" }, label)),
        h("th", {}, "Mean coefficients (u)"),
      ),
    ),
    h(
      "tbody",
      {},
      found.map((c) =>
        h(
          "tr",
          { dataset: { diameter: c.outer_diameter_mm, voltage: c.voltage_v } },
          h("td", { class: "num" }, num(c.outer_diameter_mm, 2)),
          h("td", { class: "num" }, num(c.voltage_v, 2)),
          h(
            "td",
            { class: "num" },
            c.n,
            c.imported_runs ? h("span", { class: "note" }, ` (${c.imported_runs} imported)`) : "",
          ),
          QUANTITIES.map(([key, , digits]) => h("td", { class: "num" }, spread(c[key], digits))),
          h("td", {}, coefficients(c.coefficients_u)),
        ),
      ),
    ),
  );
}

function coefficients({ mean, sd, degree, runs }) {
  return h(
    "details",
    {},
    h("summary", {}, `degree ${degree}, ${runs} run${runs === 1 ? "" : "s"}`),
    h(
      "table",
      {},
      ["x", "y", "z"].map((axis) =>
        h(
          "tr",
          {},
          h("th", {}, axis),
          mean[axis].map((m, n) =>
            h(
              "td",
              { class: "num" },
              sd ? `${m.toPrecision(4)} ± ${sd[axis][n].toPrecision(2)}` : m.toPrecision(4),
            ),
          ),
        ),
      ),
    ),
  );
}
