// Sort a table.sortable by the clicked heading: numbers by their data-value, text as text;
// empty values last. A second click reverses the order.
(function () {
  for (const table of document.querySelectorAll("table.sortable")) {
    const heads = Array.from(table.tHead.rows[0].cells);
    heads.forEach((th, col) => th.addEventListener("click", () => {
      const asc = th.getAttribute("aria-sort") !== "ascending";
      heads.forEach((h) => h.removeAttribute("aria-sort"));
      th.setAttribute("aria-sort", asc ? "ascending" : "descending");
      const numeric = th.dataset.type === "num";
      const key = (row) => {
        const cell = row.cells[col];
        const text = cell.dataset.value !== undefined ? cell.dataset.value : cell.textContent;
        return numeric ? (text === "" ? NaN : Number(text)) : text.trim();
      };
      const body = table.tBodies[0];
      const rows = Array.from(body.rows);
      rows.sort((a, b) => {
        const x = key(a), y = key(b);
        const xm = numeric ? Number.isNaN(x) : x === "", ym = numeric ? Number.isNaN(y) : y === "";
        if (xm || ym) return xm - ym;
        const c = numeric ? x - y : x.localeCompare(y);
        return asc ? c : -c;
      });
      rows.forEach((r) => body.appendChild(r));
    }));
  }
})();
