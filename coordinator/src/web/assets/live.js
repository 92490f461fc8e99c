// The dashboard's one script. The pages read without it; it adds live
// updates (the page's <main> is fetched again every two seconds while
// runs are open, and swapped in place) and row clicks that open a run.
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
      const resp = await fetch(location.href, { credentials: "same-origin", cache: "no-store" });
      if (resp.ok) {
        const doc = new DOMParser().parseFromString(await resp.text(), "text/html");
        const next = doc.querySelector("main");
        if (next) {
          now.innerHTML = next.innerHTML;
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
