// The dashboard's one script. The pages read without it; it adds live
// updates (the page's <main> is fetched again every two seconds while
// runs are open, and swapped in place) and row clicks that open a run.
// A sweep page's figures change only when a run's state does: the refresh
// names the ones it shows (their tag), and the coordinator then sends an
// empty placeholder for them, which the figures already here fill.
"use strict";

const PERIOD_MS = 2000;

function main() {
  return document.querySelector("main");
}

async function refresh() {
  const now = main();
  if (!now || now.dataset.live !== "1") return;
  if (!document.hidden) {
    try {
      const shown = now.querySelector("#figures[data-tag]:not([data-keep])");
      const headers = shown ? { "X-Mergesweep-Figures": shown.dataset.tag } : {};
      const resp = await fetch(location.href, { credentials: "same-origin", cache: "no-store", headers });
      if (resp.ok) {
        const doc = new DOMParser().parseFromString(await resp.text(), "text/html");
        const next = doc.querySelector("main");
        const keep = next && next.querySelector("#figures[data-keep]");
        if (keep && !(shown && shown.dataset.tag === keep.dataset.tag)) {
          // Not the figures shown here (cannot happen but by a race): ask
          // for the page in full.
          location.reload();
          return;
        }
        if (next) {
          if (keep) keep.replaceWith(shown);
          now.replaceChildren(...next.childNodes);
          now.dataset.live = next.dataset.live;
          document.title = doc.title;
        }
      } else if (resp.status === 401 || resp.redirected) {
        location.reload();
        return;
      }
    } catch (e) {
      // The coordinator may be restarting: try again next period.
    }
  }
  setTimeout(refresh, PERIOD_MS);
}

document.addEventListener("click", (ev) => {
  if (ev.target.closest("a, button, input, select")) return;
  const row = ev.target.closest("tr[data-href]");
  if (row) location.href = row.dataset.href;
});

document.addEventListener("change", (ev) => {
  if (ev.target.matches("form.filter select")) ev.target.form.submit();
});

setTimeout(refresh, PERIOD_MS);
