// A tiny element builder: text is always text (never parsed as HTML), so what the API returns
// (labels, errors) cannot inject markup.

/**
 * Make an element. `props`: `class`, `dataset` (an object), `on<event>` (a listener), other keys
 * as attributes (`true` for an empty attribute; null, undefined and false are left out).
 * Children: nodes, strings, numbers, arrays of them, null (skipped).
 */
export function h(tag, props = {}, ...children) {
  const element = document.createElement(tag);
  for (const [key, value] of Object.entries(props ?? {})) {
    if (value == null || value === false) continue;
    if (key === "class") element.className = value;
    else if (key === "dataset") Object.assign(element.dataset, value);
    else if (key.startsWith("on")) element.addEventListener(key.slice(2), value);
    else element.setAttribute(key, value === true ? "" : String(value));
  }
  element.append(...flatten(children));
  return element;
}

function flatten(children) {
  return children
    .flat(Infinity)
    .filter((child) => child != null && child !== false)
    .map((child) => (child instanceof Node ? child : document.createTextNode(String(child))));
}

/** A refusal by the page itself, before anything is sent: its message says what to fix. */
export class InputError extends Error {}

/** `x` with `digits` decimals, or an en dash for a missing value. */
export function num(x, digits = 3) {
  return x == null || Number.isNaN(x) ? "–" : Number(x).toFixed(digits);
}

/** A status word, styled by its value. */
export const status = (value) => h("span", { class: `status status-${value}` }, value);

/**
 * The badge of a run's quality verdict, `{passed, reasons}` (null before a run succeeded): the
 * reasons of a failed one on hover. A failed run is left out of the models and comparisons.
 */
export function qualityBadge(quality) {
  if (!quality) return h("span", { class: "quality", dataset: { quality: "none" } }, "–");
  const verdict = quality.passed ? "passed" : "failed";
  return h(
    "span",
    {
      class: `quality quality-${verdict}`,
      dataset: { quality: verdict },
      title: quality.passed ? null : quality.reasons.join("\n"),
    },
    quality.passed ? "quality passed" : "quality failed",
  );
}

/** Sleep `ms`, or stop early (rejecting) when `signal` aborts. */
export function sleep(ms, signal) {
  return new Promise((resolve, reject) => {
    const timer = setTimeout(resolve, ms);
    signal?.addEventListener(
      "abort",
      () => {
        clearTimeout(timer);
        reject(signal.reason);
      },
      { once: true },
    );
  });
}
