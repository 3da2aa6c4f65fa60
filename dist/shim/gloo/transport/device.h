// See README.md: incomplete declarations (held through smart pointers only).
#pragma once

namespace gloo {
namespace transport {
class Device;
class UnboundBuffer;
} // namespace transport
} // namespace gloo
