// The page's shell: the token form, the routes (#/, #/experiments/<id>, #/comparisons), and a
// fresh AbortSignal per view so that leaving a view stops its polling and frees its viewer.

import { ApiError, forgetToken, getJson, setToken, token } from "./api.js";
import { comparisonsView } from "./comparisons.js";
import { h } from "./dom.js";
import { experimentView } from "./experiment.js";
import { experimentsView } from "./experiments.js";

const main = document.getElementById("main");
const forget = document.getElementById("forget-token");
let current = null; // the AbortController of the view on screen

const routes = [
  [/^#?\/?$/, () => experimentsView],
  [/^#\/experiments\/([\w-]+)$/, () => experimentView],
  [/^#\/comparisons$/, () => comparisonsView],
];

function show(view, ...args) {
  current?.abort();
  current = new AbortController();
  main.replaceChildren();
  view(main, current.signal, ...args);
}

function route() {
  if (!token()) {
    show(tokenForm);
    return;
  }
  forget.hidden = false;
  const hash = decodeURIComponent(location.hash);
  for (const [pattern, view] of routes) {
    const match = pattern.exec(hash);
    if (match) {
      show(view(), ...match.slice(1));
      return;
    }
  }
  show((into) =>
    into.append(h("h1", {}, "Not found"), h("p", {}, h("a", { href: "#/" }, "Experiments"))),
  );
}

/** Ask for the token once; it is checked with one read before the page goes on. */
function tokenForm(into, _signal, message = null) {
  forget.hidden = true;
  const input = h("input", {
    type: "password",
    name: "token",
    autocomplete: "off",
    required: true,
    size: 48,
  });
  const problem = h("p", { class: "error", role: "alert" }, message);
  const form = h(
    "form",
    { class: "panel", id: "token-form" },
    h(
      "label",
      {},
      "Access token (made by helixlab token create, or printed by helixlab serve)",
      input,
    ),
    h("p", { class: "note" }, "Kept in this tab only (session storage); sent as a Bearer header."),
    h("button", { type: "submit" }, "Continue"),
    problem,
  );
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    setToken(input.value.trim());
    try {
      await getJson("/experiments");
      route();
    } catch (error) {
      forgetToken();
      problem.textContent = error instanceof ApiError ? error.detail : String(error);
    }
  });
  into.append(h("h1", {}, "helixlab"), form);
  input.focus();
}

window.addEventListener("hashchange", route);
window.addEventListener("helixlab:unauthorized", (event) => show(tokenForm, event.detail));
forget.addEventListener("click", () => {
  forgetToken();
  route();
});
route();
