// Keyboard shortcuts of the review page. It only moves focus, checks radio buttons and submits the
// form: it never reads or writes markup (no innerHTML), so no text of a caption is ever parsed.
"use strict";
(function () {
  const form = document.getElementById("review-form");
  if (!form) return;
  const rows = Array.from(document.querySelectorAll("tr.part"));
  let at = 0;
  function paint() {
    rows.forEach(function (row, i) {
      row.classList.toggle("focused", i === at);
      const checked = row.querySelector("input[type=radio]:checked");
      row.classList.toggle("right", !!checked && checked.value === "right");
      row.classList.toggle("wrong", !!checked && checked.value === "wrong");
    });
    if (rows[at]) rows[at].scrollIntoView({ block: "nearest" });
  }
  function mark(row, value) {
    const input = row.querySelector("input[type=radio][value=" + value + "]");
    if (input) input.checked = true;
  }
  function typing(target) {
    return target && (target.tagName === "TEXTAREA" || target.tagName === "INPUT" && target.type === "text" || target.tagName === "SELECT");
  }
  document.addEventListener("keydown", function (event) {
    if (event.altKey || event.metaKey) return;
    if (event.key === "Enter" && (event.ctrlKey || !typing(event.target))) {
      event.preventDefault();
      form.requestSubmit();
      return;
    }
    if (typing(event.target) || event.ctrlKey) return;
    const link = { "]": "next-link", "[": "prev-link" }[event.key];
    if (link && document.getElementById(link)) { window.location.assign(document.getElementById(link).href); return; }
    if (event.key === "j" || event.key === "ArrowDown") at = Math.min(rows.length - 1, at + 1);
    else if (event.key === "k" || event.key === "ArrowUp") at = Math.max(0, at - 1);
    else if (event.key === "y") { mark(rows[at], "right"); at = Math.min(rows.length - 1, at + 1); }
    else if (event.key === "n") { mark(rows[at], "wrong"); }
    else if (event.key === "a") rows.forEach(function (row) { if (!row.querySelector("input:checked")) mark(row, "right"); });
    else return;
    event.preventDefault();
    paint();
  });
  form.addEventListener("change", paint);
  paint();
})();
