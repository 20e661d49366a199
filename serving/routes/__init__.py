"""The API's routers, one module per concern; ``create_app`` includes them (a browser view is
one more router)."""
