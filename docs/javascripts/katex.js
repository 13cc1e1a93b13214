// Typeset the math that pymdownx.arithmatex (generic mode) wraps in .arithmatex elements: \(...\)
// inline, \[...\] or a LaTeX environment as a display; and the inline math of headings, which the
// table of contents copies as plain text. KaTeX ships with the site (vendor/katex), so pages render
// without a network. document$ re-runs this after each instant navigation.
function typesetArithmatex(el) {
  let tex = el.textContent.trim();
  let display = el.tagName === "DIV";
  if (tex.startsWith("\\(") && tex.endsWith("\\)")) {
    tex = tex.slice(2, -2);
    display = false;
  } else if (tex.startsWith("\\[") && tex.endsWith("\\]")) {
    tex = tex.slice(2, -2);
    display = true;
  }
  katex.render(tex, el, { displayMode: display, throwOnError: false });
}

function typesetInlineText(el) {
  const parts = el.textContent.split(/\\\((.+?)\\\)/);
  el.textContent = "";
  parts.forEach((part, i) => {
    if (i % 2 === 0) {
      el.append(part);
    } else {
      const span = document.createElement("span");
      katex.render(part, span, { throwOnError: false });
      el.append(span);
    }
  });
}

document$.subscribe(({ body }) => {
  body.querySelectorAll(".arithmatex").forEach(typesetArithmatex);
  for (const el of body.querySelectorAll(".md-nav__link, .md-nav__link *")) {
    if (el.childElementCount === 0 && el.textContent.includes("\\(")) typesetInlineText(el);
  }
});
