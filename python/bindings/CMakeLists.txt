find_package(Python 3.10 REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)

pybind11_add_module(_engine engine_module.cpp)
target_link_libraries(_engine PRIVATE r2diff::r2diff)
install(TARGETS _engine LIBRARY DESTINATION .)
