"""The prediction service: the registry's models over HTTP, on the ETL's feature code
(``drivecast serve``; ``serving.app.create_app``; ``serving.client``)."""
