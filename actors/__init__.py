"""Collection: exploration, n-step assembly, Collector, Evaluator. Imports only common/."""
