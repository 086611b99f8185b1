# Example programs arrive with the Predictor; each is built and run by a test.
