"""The rules every part of the orchestrator shares, pure (no ray, no mlflow): a spec, its price, parts and
scores, the messages and files that carry it, a failure said in one line, a service's health probe."""
