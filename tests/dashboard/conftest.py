from tests.batch.conftest import batch_heads  # noqa: F401  (the same small HM08 heads)
