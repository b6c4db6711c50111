// microgeo studio dashboard: sign-in, hash routing, roles, and the page lifecycle.
// Pages live in pages/*.js; each is `async function page(ctx)` that renders into ctx.main and
// may poll with ctx.every(); everything a page started stops when the route changes.

import { api, ApiError, clearToken, getToken, plainWords, setToken, whoAmI } from "./api.js";
import { h, clear, notice } from "./ui.js";
import { sessionsPage, sessionPage } from "./pages/sessions.js";
import { jobsPage, jobPage } from "./pages/jobs.js";
import { exemplarsPage, exemplarPage } from "./pages/exemplars.js";
import { synthesisPage, synthesisJobPage } from "./pages/synthesis.js";
import { scansPage, scanPage } from "./pages/scans.js";
import { adminPage } from "./pages/admin.js";

// What each role may do: the API enforces it; the dashboard only leaves out what would be
// refused (api/deps.py: capture sees its own sessions and their jobs; staff and pipeline read
// everything and start work; admin also manages tokens and webhooks).
const CAPS = {
  capture: ["sessions", "jobs"],
  staff: ["sessions", "jobs", "exemplars", "synthesis", "operate"],
  pipeline: ["sessions", "jobs", "exemplars", "synthesis", "operate"],
  admin: ["sessions", "jobs", "exemplars", "synthesis", "operate", "admin"],
};

const NAV = [
  { cap: "sessions", href: "#/sessions", text: "Sessions" },
  { cap: "jobs", href: "#/jobs", text: "Jobs" },
  { cap: "exemplars", href: "#/exemplars", text: "Exemplars" },
  { cap: "synthesis", href: "#/scans", text: "Scans" },
  { cap: "synthesis", href: "#/synthesis", text: "Synthesis" },
  { cap: "admin", href: "#/admin", text: "Admin" },
];

const ROUTES = [
  [/^\/sessions$/, sessionsPage, "sessions"],
  [/^\/sessions\/([A-Za-z0-9_-]+)$/, sessionPage, "sessions"],
  [/^\/jobs$/, jobsPage, "jobs"],
  [/^\/jobs\/([A-Za-z0-9_-]+)$/, jobPage, "jobs"],
  [/^\/exemplars$/, exemplarsPage, "exemplars"],
  [/^\/exemplars\/([A-Za-z0-9_-]+)$/, exemplarPage, "exemplars"],
  [/^\/scans$/, scansPage, "synthesis"],
  [/^\/scans\/([A-Za-z0-9_-]+)$/, scanPage, "synthesis"],
  [/^\/synthesis$/, synthesisPage, "synthesis"],
  [/^\/synthesis\/([A-Za-z0-9_-]+)$/, synthesisJobPage, "synthesis"],
  [/^\/admin$/, adminPage, "admin"],
];

const REFUSALS = {
  exemplars: "Exemplars, scans and synthesis are for studio staff.",
  synthesis: "Exemplars, scans and synthesis are for studio staff.",
  admin: "Managing API tokens and webhooks needs an admin token.",
  sessions: "This page is not available to your token.",
  jobs: "This page is not available to your token.",
};

const state = { me: null, ctrl: null, path: null };

const el = {
  header: document.getElementById("site-header"),
  nav: document.getElementById("nav"),
  who: document.getElementById("who"),
  main: document.getElementById("main"),
};

export function can(cap) {
  return !!state.me && (CAPS[state.me.role] || []).includes(cap);
}

function parseHash() {
  const raw = location.hash.replace(/^#/, "") || "/";
  const [path, qs] = raw.split("?");
  return { path: path || "/", query: new URLSearchParams(qs || "") };
}

function defaultPath() {
  return can("jobs") && !can("exemplars") ? "/sessions" : "/jobs";
}

function renderChrome() {
  clear(el.nav);
  clear(el.who);
  if (!state.me) {
    el.nav.hidden = true;
    return;
  }
  el.nav.hidden = false;
  const { path } = parseHash();
  const ul = h("ul");
  for (const item of NAV) {
    if (!can(item.cap)) continue; // not offered: the role may not use it
    const current = path === item.href.slice(1) || path.startsWith(item.href.slice(1) + "/");
    ul.append(h("li", {}, h("a", { href: item.href, "aria-current": current ? "page" : null }, item.text)));
  }
  el.nav.append(ul);
  const name = state.me.name || "token";
  el.who.append(
    h("span", { class: "who-text" }, "Signed in: ", h("strong", { id: "who-name" }, `${name}`),
      h("span", { class: `role role-${state.me.role}`, id: "who-role" }, state.me.role)),
    h("button", { type: "button", id: "sign-out", onclick: signOut }, "Sign out"),
  );
}

function signOut(message) {
  clearToken();
  state.me = null;
  if (state.ctrl) state.ctrl.abort();
  renderChrome();
  signInPage(typeof message === "string" ? message : null);
}

function signInPage(message) {
  document.title = "Sign in · microgeo studio";
  const main = clear(el.main);
  const input = h("input", { id: "token", name: "token", type: "password", autocomplete: "off", spellcheck: "false",
    required: "", "aria-describedby": "token-help", size: "48" });
  const err = h("div", { id: "signin-error", "aria-live": "assertive" });
  if (message) err.append(notice("error", message));
  const submit = h("button", { type: "submit", class: "primary" }, "Sign in");
  const form = h("form", { class: "card signin", novalidate: "" },
    h("h1", { tabindex: "-1" }, "Sign in to microgeo studio"),
    h("p", { id: "token-help" }, "Paste an API token (it starts with mg_). Make one with ",
      h("code", {}, "microgeo token create --role staff"), ", or ask an admin. ",
      "The token stays in this browser tab only (session storage) and is sent to the API as a bearer token."),
    h("label", { for: "token" }, "API token"), input, err, h("div", { class: "actions" }, submit));
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    clear(err);
    const token = input.value.trim();
    if (!token) {
      err.append(notice("error", "Please paste a token first."));
      input.focus();
      return;
    }
    submit.disabled = true;
    try {
      const me = await whoAmI(token);
      setToken(token);
      state.me = me;
      renderChrome();
      route(true);
    } catch (ex) {
      err.append(notice("error", ex instanceof ApiError && ex.status === 401
        ? "This token was not accepted: it is unknown or has been revoked."
        : plainWords(ex)));
      input.focus();
    } finally {
      submit.disabled = false;
    }
  });
  main.append(form);
  input.focus();
}

function refusal(main, cap) {
  const role = state.me.role;
  main.append(h("section", { class: "card refusal" },
    h("h1", { tabindex: "-1" }, "Not available with this token"),
    notice("error", `${REFUSALS[cap] || "This page is not available to your token."} Your token's role is ${role}, ` +
      "so the dashboard does not offer it, and the API refuses these requests as well."),
    h("p", {}, "Sign in with a token that has the right role, or go back to ",
      h("a", { href: `#${defaultPath()}` }, "your start page"), ".")));
}

function makeContext(path, query, params, signal) {
  const main = el.main;
  const errors = h("div", { class: "page-errors", "aria-live": "assertive" });
  const ctx = {
    main,
    path,
    query,
    params,
    signal,
    me: state.me,
    can,
    errors,
    /** Run ``fn`` every ``ms`` while this page is shown (never two at once; paused while the tab is hidden). */
    every(ms, fn) {
      let timer = null;
      const tick = async () => {
        if (signal.aborted) return;
        if (!document.hidden) {
          try {
            await fn();
            ctx.clearError("poll");
          } catch (err) {
            if (err.name !== "AbortError" && !signal.aborted) ctx.error(err, "poll", "Live updates paused: ");
          }
        }
        if (!signal.aborted) timer = setTimeout(tick, typeof ms === "function" ? ms() : ms);
      };
      timer = setTimeout(tick, typeof ms === "function" ? ms() : ms);
      signal.addEventListener("abort", () => clearTimeout(timer));
    },
    error(err, key = "page", prefix = "") {
      if (signal.aborted || (err && err.name === "AbortError")) return;
      ctx.clearError(key);
      const n = notice("error", prefix + plainWords(err));
      n.dataset.key = key;
      errors.append(n);
    },
    clearError(key) {
      for (const n of [...errors.children]) if (n.dataset.key === key) n.remove();
    },
    setQuery(values) {
      const q = new URLSearchParams();
      for (const [k, v] of Object.entries(values)) if (v !== undefined && v !== null && v !== "") q.set(k, v);
      const s = q.toString();
      location.hash = `#${path}${s ? `?${s}` : ""}`;
    },
    navigate(hash) {
      location.hash = hash;
    },
    title(text) {
      document.title = `${text} · microgeo studio`;
    },
  };
  return ctx;
}

async function route(focus = false) {
  if (!state.me) return;
  let { path, query } = parseHash();
  if (path === "/" || path === "/signin") {
    history.replaceState(null, "", `#${defaultPath()}`);
    ({ path, query } = parseHash());
  }
  const samePath = path === state.path;
  state.path = path;
  renderChrome();
  if (state.ctrl) state.ctrl.abort();
  const ctrl = (state.ctrl = new AbortController());
  const focusedId = document.activeElement && document.activeElement.id;
  const main = clear(el.main);
  const found = ROUTES.map(([re, page, cap]) => [path.match(re), page, cap]).find(([m]) => m);
  if (!found) {
    main.append(h("section", { class: "card" }, h("h1", { tabindex: "-1" }, "No such page"),
      h("p", {}, `There is no page at ${path}. Go to `, h("a", { href: `#${defaultPath()}` }, "the start page"), ".")));
    main.querySelector("h1").focus();
    return;
  }
  const [match, page, cap] = found;
  if (!can(cap)) {
    document.title = "Not available · microgeo studio";
    refusal(main, cap);
    main.querySelector("h1").focus();
    return;
  }
  const ctx = makeContext(path, query, match.slice(1), ctrl.signal);
  main.append(ctx.errors);
  try {
    await page(ctx);
  } catch (err) {
    if (err.name !== "AbortError" && !ctrl.signal.aborted) ctx.error(err);
  }
  if (ctrl.signal.aborted) return;
  // Keep the keyboard where it was when only the query changed (filters, pages); on a new
  // page, start at its heading.
  const again = focusedId && document.getElementById(focusedId);
  if (samePath && again && !focus) again.focus();
  else {
    const h1 = main.querySelector("h1");
    if (h1) {
      h1.setAttribute("tabindex", "-1");
      h1.focus({ preventScroll: true });
    }
  }
}

window.addEventListener("hashchange", () => route());
window.addEventListener("microgeo:unauthorized", () => {
  if (state.me) signOut("Your token is no longer accepted (unknown or revoked). Please sign in again.");
});
document.getElementById("skip").addEventListener("click", (e) => {
  e.preventDefault();
  const target = el.main.querySelector("h1") || el.main;
  target.setAttribute("tabindex", "-1");
  target.focus();
});

async function boot() {
  const token = getToken();
  if (!token) {
    signInPage();
    return;
  }
  try {
    state.me = await whoAmI(token);
    renderChrome();
    route(true);
  } catch (err) {
    if (err instanceof ApiError && err.status === 401) {
      clearToken();
      signInPage("Your saved token is no longer accepted (unknown or revoked). Please sign in again.");
    } else {
      signInPage(plainWords(err));
    }
  }
}

// Expose a little for the browser tests and for people poking in the console.
window.microgeo = { api, can, get me() { return state.me; } };
boot();
