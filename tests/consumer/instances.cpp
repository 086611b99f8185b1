// The one translation unit of the consumer that compiles Model<float> and Predictor<float> (r2diff/instantiate.hpp).
#include <r2diff/instantiate.hpp>
