"""Adapters for the external suites. Each module registers its family when imported and must stay cheap
to import: the suite's own package is imported only inside the env factory, which raises MissingExtraError
(naming the pip extra) when the suite is not installed."""
