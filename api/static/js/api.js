// The REST API from the page: every call carries the token as a Bearer header, never in a URL.
// Downloads and images go through fetch too (an <a href> or <img src> cannot send a header):
// the body becomes a Blob behind an object URL.

export const API = "/api/v1";
const KEY = "helixlab.token";

/** A refusal of the API: its HTTP status and its `detail`. */
export class ApiError extends Error {
  constructor(status, detail) {
    super(detail);
    this.status = status;
    this.detail = detail;
  }
}

export const token = () => sessionStorage.getItem(KEY);
export const setToken = (value) => sessionStorage.setItem(KEY, value);
export const forgetToken = () => sessionStorage.removeItem(KEY);

async function detailOf(response) {
  try {
    const body = await response.json();
    const detail = body.detail ?? body;
    return typeof detail === "string" ? detail : JSON.stringify(detail);
  } catch {
    return `${response.status} ${response.statusText}`.trim();
  }
}

/**
 * fetch `API + path` with the token; the Response when it is 2xx, else an ApiError.
 * A 401 also forgets the token and tells the page (event "helixlab:unauthorized").
 */
export async function request(path, { method = "GET", body, headers = {}, signal } = {}) {
  const bearer = token();
  const response = await fetch(API + path, {
    method,
    body,
    signal,
    cache: "no-store",
    headers: bearer ? { ...headers, Authorization: `Bearer ${bearer}` } : headers,
  });
  if (!response.ok) {
    const detail = await detailOf(response);
    if (response.status === 401) {
      forgetToken();
      window.dispatchEvent(new CustomEvent("helixlab:unauthorized", { detail }));
    }
    throw new ApiError(response.status, detail);
  }
  return response;
}

export const getJson = async (path, options) => (await request(path, options)).json();

/** The path (below API) of the next page a `Link` header names (`<…>; rel="next"`), or null. */
export function nextPage(link) {
  const found = link && /<([^>]+)>\s*;\s*rel="next"/.exec(link);
  if (!found) return null;
  const url = new URL(found[1], location.href);
  return url.pathname.startsWith(API) ? url.pathname.slice(API.length) + url.search : null;
}

/**
 * Every page of the list at `path`, following each answer's `Link` to the next: `onPage`
 * gets each page's items as it arrives; the whole list is returned.
 */
export async function getAllPages(path, { signal, onPage } = {}) {
  const all = [];
  for (let next = path; next; ) {
    const response = await request(next, { signal });
    const items = await response.json();
    all.push(...items);
    onPage?.(items);
    next = nextPage(response.headers.get("Link"));
  }
  return all;
}

/** An object URL of the body at `path` (revoke it when done). */
export async function objectUrl(path, options) {
  return URL.createObjectURL(await (await request(path, options)).blob());
}

/**
 * Save the body at `path` through a Blob, the browser's own download: named as the response's
 * Content-Disposition says, else `filename`.
 */
export async function download(path, filename) {
  const response = await request(path);
  const disposition = response.headers.get("Content-Disposition") ?? "";
  const named = /filename="([^"]+)"/.exec(disposition);
  const url = URL.createObjectURL(await response.blob());
  const link = document.createElement("a");
  link.href = url;
  link.download = named ? named[1] : filename;
  document.body.append(link);
  link.click();
  link.remove();
  // the browser has taken the blob once the click is handled; keep it a little anyway
  setTimeout(() => URL.revokeObjectURL(url), 60_000);
}

/** Overall progress of a job, 0–1: the mean of its stages' progress (done is 1). */
export function jobProgress(job) {
  if (job.status === "succeeded") return 1;
  if (!job.stages.length) return 0;
  return job.stages.reduce((sum, stage) => sum + stage.progress, 0) / job.stages.length;
}

export const finished = (status) => status === "succeeded" || status === "failed";
