// The API reference page: Swagger UI, served from this server (no CDN), on /openapi.json.
window.ui = SwaggerUIBundle({ url: "/openapi.json", dom_id: "#swagger-ui" });
