"""The HTTP surface: routes, request/response models, OpenAPI docs, websockets, security."""
