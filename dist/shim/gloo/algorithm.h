// See README.md: ProcessGroupGloo.hpp includes it; only Context is named.
#pragma once
#include <gloo/context.h>
