"""The dashboard's static files (``index.html`` and ``static/``), served by the API app."""
