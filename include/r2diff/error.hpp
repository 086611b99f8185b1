// The one exception type of the engine. Thrown only outside the hot path (loading, construction);
// its message names the tensor or field at fault and what was expected.
#pragma once

#include <stdexcept>
#include <string>

namespace r2diff {

struct Error : std::runtime_error {
  using std::runtime_error::runtime_error;
};

}  // namespace r2diff
