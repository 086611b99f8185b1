// Opt-in: the float model and predictor compiled once. Include this header in exactly one translation unit of a
// program, built without R2DIFF_EXTERN_TEMPLATES, and define R2DIFF_EXTERN_TEMPLATES for every other translation
// unit: they include the engine's headers as before but do not instantiate Model<float> and Predictor<float>
// again, which roughly halves their compile time (docs/engine.md, "Build time"). Without the macro nothing
// changes: each translation unit instantiates what it uses, as with any header-only library.
#pragma once

#ifdef R2DIFF_EXTERN_TEMPLATES
#error "r2diff/instantiate.hpp defines what R2DIFF_EXTERN_TEMPLATES declares extern: build this TU without it"
#endif

#include "r2diff/predictor.hpp"

namespace r2diff {
template class Model<float>;
template class Predictor<float>;
}  // namespace r2diff
