// A consumer's program: it includes the installed umbrella header, instantiates the predictor and the double
// model (so the templates compile with this project's warnings as errors) and names a missing model file. It is
// built with R2DIFF_EXTERN_TEMPLATES: Predictor<float> links from instances.cpp, Model<double> instantiates here.
#include <r2diff/r2diff.hpp>

#include <cstdio>
#include <cstring>
#include <string>

int main() {
  std::printf("r2diff %s\n", r2diff::kVersionString);
  try {
    r2diff::Predictor<float> predictor("/nonexistent/model.safetensors", r2diff::PredictorOptions{});
    return 1;
  } catch (const r2diff::Error& error) {
    if (std::string(error.what()).find("/nonexistent/model.safetensors") == std::string::npos) return 1;
  }
  try {
    r2diff::Model<double> model("/nonexistent/model.safetensors");
    return 1;
  } catch (const r2diff::Error&) {
  }
  return std::strlen(r2diff::kVersionString) > 0 ? 0 : 1;
}
