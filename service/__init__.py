"""DeepCollide HTTP service: FastAPI app factory, micro-batched predictions, typed client.

`service.app.create_app(settings)` builds the app; `service.client.DeepCollideClient` talks
to it. The package root imports nothing, so a client does not pull in FastAPI or torch.
"""
