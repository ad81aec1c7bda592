// An independent ROS 2 camera for tests/integrations/test_ros2_graph.py: eProsima Fast DDS (Debian's
// libfastrtps) publishing sensor_msgs/msg/Image, its CDR layout written here by hand from
// sensor_msgs/msg/Image.msg (std_msgs/Header header, uint32 height, uint32 width,
// string encoding, uint8 is_bigendian, uint32 step, uint8[] data).
//
// usage: fastdds_camera DOMAIN TOPIC WIDTH HEIGHT FPS COUNT
// Frame n is bgr8 with every pixel (n % 256, 255 - n % 256, 7), rows padded to WIDTH*3 + 4
// bytes (as drivers that align rows do); stamped with the wall clock (CLOCK_REALTIME) at
// sending. It waits for a subscriber, then prints one JSON line per frame sent:
//   {"n": n, "t": <CLOCK_MONOTONIC s>, "sec": ..., "nanosec": ...}
// Loopback only: UDPv4, whitelist 127.0.0.1, initial peer 127.0.0.1, no shared memory.

#include <fastcdr/Cdr.h>
#include <fastcdr/FastBuffer.h>
#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/publisher/qos/DataWriterQos.hpp>
#include <fastdds/dds/topic/TopicDataType.hpp>
#include <fastdds/dds/topic/TypeSupport.hpp>
#include <fastdds/rtps/transport/UDPv4TransportDescriptor.h>

#include <chrono>
#include <cstdint>
#include <ctime>
#include <iostream>
#include <memory>
#include <string>
#include <thread>
#include <vector>

using namespace eprosima::fastdds::dds;
using eprosima::fastrtps::rtps::InstanceHandle_t;
using eprosima::fastrtps::rtps::SerializedPayload_t;

struct Image {
  int32_t sec = 0;
  uint32_t nanosec = 0;
  std::string frame_id = "camera";
  uint32_t height = 0, width = 0;
  std::string encoding = "bgr8";
  uint8_t is_bigendian = 0;
  uint32_t step = 0;
  std::vector<uint8_t> data;
};

class ImageType : public TopicDataType {
 public:
  explicit ImageType(uint32_t max_bytes) {
    setName("sensor_msgs::msg::dds_::Image_");
    m_typeSize = max_bytes + 256;
    m_isGetKeyDefined = false;
  }
  bool serialize(void* data, SerializedPayload_t* payload) override {
    auto* image = static_cast<Image*>(data);
    eprosima::fastcdr::FastBuffer buffer(reinterpret_cast<char*>(payload->data), payload->max_size);
    eprosima::fastcdr::Cdr cdr(buffer, eprosima::fastcdr::Cdr::LITTLE_ENDIANNESS,
                               eprosima::fastcdr::Cdr::DDS_CDR);
    payload->encapsulation = CDR_LE;
    cdr.serialize_encapsulation();
    cdr << image->sec << image->nanosec << image->frame_id << image->height << image->width
        << image->encoding << image->is_bigendian << image->step << image->data;
    payload->length = static_cast<uint32_t>(cdr.getSerializedDataLength());
    return true;
  }
  bool deserialize(SerializedPayload_t*, void*) override { return false; }  // never reads
  std::function<uint32_t()> getSerializedSizeProvider(void*) override {
    return [this]() { return m_typeSize; };
  }
  void* createData() override { return new Image(); }
  void deleteData(void* data) override { delete static_cast<Image*>(data); }
  bool getKey(void*, InstanceHandle_t*, bool) override { return false; }
};

static double now_s(clockid_t clock) {
  timespec ts;
  clock_gettime(clock, &ts);
  return ts.tv_sec + ts.tv_nsec * 1e-9;
}

int main(int argc, char** argv) {
  if (argc != 7) {
    std::cerr << "usage: fastdds_camera DOMAIN TOPIC WIDTH HEIGHT FPS COUNT" << std::endl;
    return 2;
  }
  const uint32_t width = std::stoul(argv[3]), height = std::stoul(argv[4]);
  const double fps = std::stod(argv[5]);
  const int count = std::stoi(argv[6]);
  const uint32_t step = width * 3 + 4;

  DomainParticipantQos pqos;
  pqos.name("fencekit_test_camera");
  pqos.transport().use_builtin_transports = false;
  auto udp = std::make_shared<eprosima::fastdds::rtps::UDPv4TransportDescriptor>();
  udp->interfaceWhiteList.push_back("127.0.0.1");
  pqos.transport().user_transports.push_back(udp);
  eprosima::fastrtps::rtps::Locator_t peer;
  eprosima::fastrtps::rtps::IPLocator::setIPv4(peer, "127.0.0.1");
  pqos.wire_protocol().builtin.initialPeersList.push_back(peer);
  DomainParticipant* participant =
      DomainParticipantFactory::get_instance()->create_participant(std::stoi(argv[1]), pqos);
  if (participant == nullptr) return 1;
  TypeSupport type(new ImageType(step * height));
  type.register_type(participant);
  Topic* topic = participant->create_topic(argv[2], type.get_type_name(), TOPIC_QOS_DEFAULT);
  Publisher* publisher = participant->create_publisher(PUBLISHER_QOS_DEFAULT);
  DataWriterQos wqos = DATAWRITER_QOS_DEFAULT;  // a camera driver's usual: best effort
  wqos.reliability().kind = BEST_EFFORT_RELIABILITY_QOS;
  wqos.history().kind = KEEP_LAST_HISTORY_QOS;
  wqos.history().depth = 1;
  DataWriter* writer = publisher->create_datawriter(topic, wqos);

  PublicationMatchedStatus matched;
  for (int i = 0; i < 600; ++i) {
    writer->get_publication_matched_status(matched);
    if (matched.current_count > 0) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  Image image;
  image.height = height;
  image.width = width;
  image.step = step;
  image.data.assign(static_cast<size_t>(step) * height, 0);
  const auto period = std::chrono::duration<double>(1.0 / fps);
  auto due = std::chrono::steady_clock::now();
  for (int n = 0; n < count; ++n) {
    const uint8_t v = static_cast<uint8_t>(n % 256);
    for (uint32_t y = 0; y < height; ++y) {
      for (uint32_t x = 0; x < width; ++x) {
        uint8_t* px = &image.data[static_cast<size_t>(y) * step + 3 * x];
        px[0] = v;
        px[1] = static_cast<uint8_t>(255 - v);
        px[2] = 7;
      }
    }
    timespec wall;
    clock_gettime(CLOCK_REALTIME, &wall);
    const double mono = now_s(CLOCK_MONOTONIC);
    image.sec = static_cast<int32_t>(wall.tv_sec);
    image.nanosec = static_cast<uint32_t>(wall.tv_nsec);
    writer->write(&image);
    std::cout << "{\"n\": " << n << ", \"t\": " << std::fixed << mono << ", \"sec\": " << image.sec
              << ", \"nanosec\": " << image.nanosec << "}" << std::endl;
    due += std::chrono::duration_cast<std::chrono::steady_clock::duration>(period);
    std::this_thread::sleep_until(due);
  }
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  participant->delete_contained_entities();
  DomainParticipantFactory::get_instance()->delete_participant(participant);
  return 0;
}
