// Swagger UI on this service's own OpenAPI document. No validator badge (it would load an image from
// validator.swagger.io), no other host: the page's Content-Security-Policy allows this origin only.
window.addEventListener("load", function () {
  window.ui = SwaggerUIBundle({
    url: "/openapi.json",
    dom_id: "#swagger-ui",
    validatorUrl: null,
    deepLinking: true,
    presets: [SwaggerUIBundle.presets.apis],
    layout: "BaseLayout",
  });
});
