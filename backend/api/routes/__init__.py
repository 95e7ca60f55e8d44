"""The dashboard's REST routes, one module per concern, each a thin ``APIRouter`` over the
:class:`~backend.data.store.Store` (docs/dashboard.md, "REST API"): ``auth`` (login, logout, me,
users, audit), ``data`` (sessions, events, labels, timeline, frame, export), ``live`` (the live
cell and interventions), ``pages`` (the static HTML pages). ``backend.api.app`` assembles them."""
