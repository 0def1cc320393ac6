// The cell service's API page, drawn from its own /openapi.json: every endpoint, its parameters and the
// request body's fields with what each allows. No script from elsewhere (the page's CSP allows none).
"use strict";

const el = (tag, text, attrs = {}) => {
  const node = document.createElement(tag);
  if (text !== undefined && text !== null) node.textContent = String(text);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  return node;
};

function resolve(spec, schema) {
  const ref = schema && schema.$ref;
  return ref ? spec.components.schemas[ref.split("/").pop()] : schema || {};
}

function typeOf(schema) {
  if (schema.anyOf) return schema.anyOf.map(typeOf).join(" or ");
  if (schema.enum) return schema.enum.join(" | ");
  if (schema.type === "array") return `list of ${typeOf(schema.items || {})}`;
  return schema.format ? `${schema.type} (${schema.format})` : schema.type || "any";
}

function table(headings, rows) {
  const t = el("table");
  const head = el("tr");
  headings.forEach((h) => head.append(el("th", h)));
  t.append(head);
  for (const row of rows) {
    const tr = el("tr");
    row.forEach((cell) => tr.append(el("td", cell)));
    t.append(tr);
  }
  return t;
}

function operation(spec, path, method, op) {
  const section = el("section", null, { "data-path": path, "data-method": method.toUpperCase() });
  const h = el("h2");
  h.append(el("span", method.toUpperCase(), { class: `method ${method.toUpperCase()}` }), ` ${path}`);
  section.append(h, el("p", op.summary || op.description || ""));
  const params = (op.parameters || []).filter((p) => p.in !== "header");
  if (params.length) {
    section.append(table(["parameter", "in", "type", "allowed"],
      params.map((p) => [p.name, p.in, typeOf(resolve(spec, p.schema)), p.description || (p.schema || {}).description || ""])));
  }
  const body = op.requestBody && op.requestBody.content["application/json"];
  if (body) {
    const schema = resolve(spec, body.schema);
    const required = new Set(schema.required || []);
    section.append(el("p", `JSON body: ${schema.title || ""}`, { class: "muted" }), table(["field", "type", "allowed"],
      Object.entries(schema.properties || {}).map(([name, s]) =>
        [name + (required.has(name) ? " (required)" : ""), typeOf(s), s.description || ""])));
  }
  return section;
}

fetch("/openapi.json").then((resp) => resp.json()).then((spec) => {
  document.getElementById("title").textContent = `${spec.info.title} ${spec.info.version}`;
  const root = document.getElementById("paths");
  for (const [path, ops] of Object.entries(spec.paths)) {
    for (const [method, op] of Object.entries(ops)) root.append(operation(spec, path, method, op));
  }
  document.body.dataset.state = "ready";
}).catch((err) => {
  document.getElementById("paths").append(el("p", `the API description did not load: ${err.message}`));
  document.body.dataset.state = "error";
});
