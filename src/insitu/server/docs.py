"""The API docs page: plain HTML + JS served by the server itself (no CDN, works offline).

It asks for the bearer token, fetches the OpenAPI schema with it and renders every operation
with its parameters, bodies and responses.
"""

from __future__ import annotations

DOCS_HTML = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>insitu API</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
 body{font:15px/1.45 system-ui,sans-serif;margin:0 auto;max-width:70em;padding:1em 2em;color:#222}
 h1{margin:.2em 0} h2{border-bottom:1px solid #ccc;margin-top:1.6em;text-transform:capitalize}
 .op{border:1px solid #ddd;border-radius:6px;margin:.7em 0;padding:.5em .8em}
 .m{display:inline-block;min-width:4.5em;font-weight:700;font-family:monospace}
 .GET{color:#1565c0}.POST{color:#2e7d32}.DELETE{color:#c62828}.PUT,.PATCH{color:#ef6c00}
 code,pre{font-family:ui-monospace,monospace;font-size:13px} pre{background:#f6f6f6;padding:.6em;
 overflow:auto} table{border-collapse:collapse;margin:.4em 0} td,th{border:1px solid #e3e3e3;
 padding:.15em .5em;text-align:left;vertical-align:top} .d{color:#555;white-space:pre-wrap}
 #auth{background:#f4f7fb;padding:.6em;border-radius:6px} input{width:28em}
</style></head><body>
<h1>insitu HTTP API</h1>
<div id="auth">Token: <input id="token" type="password"
 placeholder="printed on first start; kept in DATA/.server/token">
 <button id="load">Load schema</button>
 <span id="status"></span></div>
<div id="intro" class="d"></div><div id="ops"></div>
<script>
"use strict";
const TOKEN_KEY = "insitu.token";  // the viewer's key (static/api.js): one paste serves both
const $ = (tag, attrs = {}, ...kids) => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  for (const k of kids) e.append(k instanceof Node ? k : document.createTextNode(String(k)));
  return e;
};
const ref = (s) => !s ? "" : s.$ref ? s.$ref.split("/").pop()
  : s.anyOf ? s.anyOf.map(ref).join(" | ") : s.type === "array" ? ref(s.items) + "[]"
  : (s.type || "") + (s.enum ? " (" + s.enum.join(", ") + ")" : "") + (s.format ? " " + s.format : "");
function render(api) {
  document.getElementById("intro").textContent = (api.info.description || "");
  const ops = document.getElementById("ops"); ops.replaceChildren();
  const byTag = {};
  for (const [path, item] of Object.entries(api.paths))
    for (const [method, op] of Object.entries(item))
      (byTag[(op.tags || ["other"])[0]] ||= []).push([method.toUpperCase(), path, op]);
  for (const [tag, list] of Object.entries(byTag)) {
    ops.append($("h2", {}, tag));
    for (const [method, path, op] of list) {
      const box = $("div", {class: "op"}, $("span", {class: "m " + method}, method),
                    $("code", {}, path), " ", $("b", {}, op.summary || ""));
      if (op.description) box.append($("div", {class: "d"}, op.description));
      if (op.parameters && op.parameters.length) {
        const t = $("table", {}, $("tr", {}, $("th", {}, "parameter"), $("th", {}, "in"),
                    $("th", {}, "type"), $("th", {}, "description")));
        for (const p of op.parameters)
          t.append($("tr", {}, $("td", {}, p.name + (p.required ? " *" : "")), $("td", {}, p.in),
                   $("td", {}, ref(p.schema)), $("td", {}, (p.description || p.schema?.description || ""))));
        box.append(t);
      }
      if (op.requestBody) box.append($("div", {}, "body: ",
        Object.entries(op.requestBody.content).map(([t, c]) => t + " " + ref(c.schema)).join("; ")));
      box.append($("div", {}, "responses: ", Object.entries(op.responses).map(([c, r]) =>
        c + " " + (r.content ? Object.entries(r.content).map(([t, x]) => t + " " + ref(x.schema)).join(", ")
                              : r.description)).join("; ")));
      if (op.security && op.security.length) box.append($("div", {class: "d"}, "needs the bearer token"));
      ops.append(box);
    }
  }
  ops.append($("h2", {}, "schemas"),
             $("pre", {}, JSON.stringify(api.components?.schemas || {}, null, 1)));
}
async function load() {
  const token = document.getElementById("token").value.trim();
  sessionStorage.setItem(TOKEN_KEY, token);
  const status = document.getElementById("status");
  const r = await fetch("openapi.json", {headers: {Authorization: "Bearer " + token}});
  if (!r.ok) { status.textContent = "HTTP " + r.status + ": " + (await r.text()); return; }
  status.textContent = "";
  render(await r.json());
}
document.getElementById("token").value = sessionStorage.getItem(TOKEN_KEY) || "";
document.getElementById("load").onclick = load;
if (document.getElementById("token").value) load();
</script></body></html>
"""
