// Umbrella header: everything a controller needs to load a model file and predict.
#pragma once

#include "r2diff/version.hpp"
